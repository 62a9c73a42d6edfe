"""Hypothesis fuzzing of the tal HDF5 reader: every damaged, mutated or truncated file is either
read into a valid Capture or rejected with :class:`refnlos.io.hdf5.CaptureFileError` — never
another exception, never a hang (hypothesis ``deadline``). The default run uses ~200 examples;
``-m slow`` runs the same properties with 10^4."""
from __future__ import annotations

import os
import tempfile
import warnings

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from refnlos.io.hdf5 import CaptureFileError, read_capture, write_capture

from _io_captures import build_capture

DATASETS = ("H", "H_format", "sensor_xyz", "laser_xyz", "sensor_grid_xyz", "sensor_grid_normals",
            "laser_grid_xyz", "laser_grid_normals", "sensor_grid_format", "laser_grid_format",
            "delta_t", "t_start", "t_accounts_first_and_last_bounces", "scene_info")

_TMP = tempfile.mkdtemp(prefix="refnlos-fuzz-")
_SEEDS = {}


def _seed_bytes(mode: str) -> bytes:
    """A valid capture file of ``mode`` (written by refnlos), as bytes."""
    if mode not in _SEEDS:
        p = os.path.join(_TMP, f"seed-{mode}.h5")
        write_capture(p, build_capture(mode, n_spads=4, n_bins=16, n_lasers=3))
        with open(p, "rb") as f:
            _SEEDS[mode] = f.read()
    return _SEEDS[mode]


def _read_or_reject(path):
    """The property: a valid Capture or CaptureFileError, nothing else."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            cap = read_capture(path)
        except CaptureFileError as e:
            assert str(e).startswith(os.fspath(path)), str(e)   # names the file
            return None
    assert cap.H.dtype == np.float32 and np.all(np.isfinite(cap.H))
    assert cap.H.shape[-2] == len(cap.spad_points)
    return cap


def _path(name="fuzz.h5"):
    return os.path.join(_TMP, name)


# -- values a dataset may be replaced with ------------------------------------------------------
_dtypes = st.sampled_from([np.float32, np.float64, np.int8, np.int64, np.uint16, np.bool_,
                           np.complex64, "S4", "U3"])
_shapes = st.lists(st.integers(0, 5), min_size=0, max_size=4).map(tuple)
_specials = st.sampled_from([0.0, -1.0, 1e308, -1e-300, np.nan, np.inf, -np.inf, 3.0, 1e-12])


@st.composite
def _values(draw):
    kind = draw(st.sampled_from(["array", "scalar", "text", "empty", "group", "enum"]))
    if kind == "array":
        dtype = np.dtype(draw(_dtypes))
        shape = draw(_shapes)
        n = int(np.prod(shape)) if shape else 1
        if dtype.kind in "SU":
            return np.array([draw(st.text(max_size=3)).encode("utf-8", "replace")[:4]
                             for _ in range(n)], dtype="S4").reshape(shape)
        vals = draw(st.lists(_specials, min_size=n, max_size=n))
        with np.errstate(all="ignore"):
            return np.array(vals, dtype=np.float64).astype(dtype).reshape(shape)
    if kind == "scalar":
        return np.float64(draw(_specials))
    if kind == "text":
        # What HDF5 can store: UTF-8 text without NUL (h5py refuses to write NUL or lone
        # surrogates, so such a "mutation" would fail in the fixture, not in the reader).
        chars = st.characters(exclude_categories=("Cs",), exclude_characters="\x00")
        return draw(st.text(chars, max_size=40))
    if kind == "empty":
        return h5py.Empty("f")
    if kind == "enum":
        return ("enum", draw(st.integers(-3, 9)))
    return "group"


def _replace(f, name, value):
    if name in f:
        del f[name]
    if isinstance(value, str) and value == "group":
        f.create_group(name)
    elif isinstance(value, tuple) and value and value[0] == "enum":
        dt = h5py.enum_dtype({"A": 0, "B": 1, "C": 3, "D": 4}, basetype="i")
        ds = f.create_dataset(name, (1,), dtype=dt)
        ds[0] = value[1] if value[1] in (0, 1, 3, 4) else 0
    else:
        f[name] = value


@st.composite
def _mutations(draw):
    ops = []
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["delete", "replace", "extra", "attr"]))
        name = draw(st.sampled_from(DATASETS))
        ops.append((op, name, draw(_values()) if op in ("replace", "extra") else None))
    return ops


def _mutated_file(mode, ops):
    p = _path()
    with open(p, "wb") as f:
        f.write(_seed_bytes(mode))
    with h5py.File(p, "r+") as f:
        for op, name, value in ops:
            if op == "delete":
                if name in f:
                    del f[name]
            elif op == "replace":
                _replace(f, name, value)
            elif op == "extra":
                _replace(f, "extra_" + name, value)
            else:
                f.attrs[name] = 1
    return p


_MODES = st.sampled_from(["single", "confocal", "exhaustive"])
_COMMON = dict(deadline=5000, suppress_health_check=[HealthCheck.too_slow,
                                                       HealthCheck.data_too_large])


def _mutation_property(mode, ops):
    _read_or_reject(_mutated_file(mode, ops))


def _truncation_property(mode, frac):
    data = _seed_bytes(mode)
    p = _path()
    with open(p, "wb") as f:
        f.write(data[:int(frac * len(data))])
    assert _read_or_reject(p) is None or frac == 1.0


def _corruption_property(mode, flips):
    data = bytearray(_seed_bytes(mode))
    for pos, byte in flips:
        data[pos % len(data)] = byte
    p = _path()
    with open(p, "wb") as f:
        f.write(bytes(data))
    _read_or_reject(p)


def _garbage_property(blob):
    p = _path()
    with open(p, "wb") as f:
        f.write(blob)
    assert _read_or_reject(p) is None


_flips = st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 255)), min_size=1,
                  max_size=16)


@settings(max_examples=90, **_COMMON)
@given(_MODES, _mutations())
def test_mutated_datasets(mode, ops):
    _mutation_property(mode, ops)


@settings(max_examples=40, **_COMMON)
@given(_MODES, st.floats(0.0, 1.0))
def test_truncated_files(mode, frac):
    _truncation_property(mode, frac)


@settings(max_examples=50, **_COMMON)
@given(_MODES, _flips)
def test_corrupted_bytes(mode, flips):
    _corruption_property(mode, flips)


@settings(max_examples=20, **_COMMON)
@given(st.binary(max_size=4096))
def test_garbage_files(blob):
    _garbage_property(blob)


def test_unmutated_seed_files_read_back():
    for mode in ("single", "confocal", "exhaustive"):
        p = _path(f"ok-{mode}.h5")
        with open(p, "wb") as f:
            f.write(_seed_bytes(mode))
        cap = _read_or_reject(p)
        assert cap is not None and cap.mode == mode


# -- the long version: 10^4 examples in all --------------------------------------------------
_SLOW = dict(_COMMON, deadline=None)


@pytest.mark.slow
@settings(max_examples=5000, **_SLOW)
@given(_MODES, _mutations())
def test_mutated_datasets_long(mode, ops):
    _mutation_property(mode, ops)


@pytest.mark.slow
@settings(max_examples=2000, **_SLOW)
@given(_MODES, st.floats(0.0, 1.0))
def test_truncated_files_long(mode, frac):
    _truncation_property(mode, frac)


@pytest.mark.slow
@settings(max_examples=2500, **_SLOW)
@given(_MODES, _flips)
def test_corrupted_bytes_long(mode, flips):
    _corruption_property(mode, flips)


@pytest.mark.slow
@settings(max_examples=500, **_SLOW)
@given(st.binary(max_size=65536))
def test_garbage_files_long(blob):
    _garbage_property(blob)

"""Hypothesis fuzzing of the command-line options themselves (beside the loader fuzzing of
tests/scene/test_scene_fuzz.py): random values for the options of ``render``,
``reconstruct`` and ``noise`` never produce a traceback; every run ends either with exit status
0 and a finite output file, or with exit status 1/2 and exactly one line on stderr.

The default run tries a few dozen combinations (a few seconds); ``-m slow`` tries many more.
Values are drawn from what users type: numbers of every size and sign, nan/inf, integers
beyond 64 bits, text, empty strings. Sizes that would make a *valid* run long (huge sample
counts, huge grids) are drawn only from the invalid side of their limits.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from refnlos.cli import main  # noqa: E402

from _cli_helpers import scene_and_capture, tiny_scene  # noqa: E402
from refnlos.io.hdf5 import read_capture  # noqa: E402

NUMBER_TEXT = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "0", "-0", "1e300", "-1e300", "1e-300", "abc", "",
                     "1,5", "0x10", "1e", " 3", str(1 << 64), str(-(1 << 70))]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-(1 << 70), max_value=1 << 70).map(str),
)
SMALL_OK_INT = st.sampled_from(["1", "2", "1000", "2000"])


def _scene():
    return tiny_scene(name="fuzz-tiny", samples=2_000, n_bins=200, resolution=(12, 8))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return scene_and_capture(tmp_path_factory.mktemp("fuzz"), _scene())


def _opt(name, values):
    return st.tuples(st.just(name), values)


RENDER_OPTS = st.lists(st.one_of(
    _opt("--samples", st.one_of(SMALL_OK_INT, st.sampled_from(["0", "-5", "1e16", "x", "2.5"]))),
    _opt("--seed", NUMBER_TEXT),
    _opt("--batch-size", st.one_of(SMALL_OK_INT, NUMBER_TEXT.filter(
        lambda t: not t.lstrip("-").isdigit() or int(t) < 1))),
    _opt("--threads", st.sampled_from(["0", "-1", "100000", "x", "nan"])),
    _opt("--checkpoint-s", NUMBER_TEXT),
    _opt("--pulse-fwhm-m", NUMBER_TEXT),
    _opt("--sensor-fwhm-m", NUMBER_TEXT),
    _opt("--estimator", st.sampled_from(["connect", "vicinity", "deterministic", "x"])),
    _opt("--mode", st.sampled_from(["single", "confocal", "exhaustive", "x"])),
), max_size=4, unique_by=lambda t: t[0])

GRID_TEXT = st.one_of(st.sampled_from(["12x8", "1x1", "0x5", "x", "100000x100000",
                                       "60000x60000", "-3x4", "3.5x2"]),
                      st.text(max_size=8))
RECON_OPTS = st.lists(st.one_of(
    _opt("--camera", st.sampled_from(["confocal", "time-gated", "steady-state", "x"])),
    _opt("--filter", st.sampled_from(["none", "laplacian", "log", "phasor", "x"])),
    _opt("--wavelength-m", NUMBER_TEXT),
    _opt("--sigma-m", NUMBER_TEXT),
    _opt("--cycles", NUMBER_TEXT),
    _opt("--grid", GRID_TEXT),
    _opt("--gate-time-m", NUMBER_TEXT),
    _opt("--extent", st.lists(NUMBER_TEXT, min_size=4, max_size=4)),
), max_size=4, unique_by=lambda t: t[0])

NOISE_OPTS = st.lists(st.one_of(
    _opt("--jitter-fwhm-m", NUMBER_TEXT),
    _opt("--photons", NUMBER_TEXT),
    _opt("--dark-counts", NUMBER_TEXT),
    _opt("--pileup-cycles", NUMBER_TEXT),
    _opt("--seed", NUMBER_TEXT),
), max_size=4, unique_by=lambda t: t[0])


def _argv(opts):
    out = []
    for name, value in opts:
        out.append(name)
        out.extend(value if isinstance(value, list) else [value])
    return out


def _check(capsys, argv, output: Path):
    import os
    if os.environ.get("FUZZ_TRACE"):
        with open(os.environ["FUZZ_TRACE"], "a") as fh:
            print("ARGV", [str(a) for a in argv], file=fh, flush=True)
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        rc = e.code
    out, err = capsys.readouterr()
    assert "Traceback" not in err, (argv, err)
    if rc == 0:
        assert output.exists(), argv
        if output.suffix == ".h5":
            H = read_capture(output).H                 # refuses NaN/inf itself
            assert np.all(np.isfinite(H))
        else:
            assert np.all(np.isfinite(np.load(output))), argv
        output.unlink()
    else:
        assert rc in (1, 2), (argv, rc, err)
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        # warnings (one line each) may precede the error line
        assert lines and ("error:" in lines[-1]), (argv, err)
        assert all(ln.startswith(("refnlos", "usage")) for ln in lines), (argv, err)
        assert not output.exists(), argv


def _fuzz(examples, derandomize=True):
    return settings(max_examples=examples, deadline=None, derandomize=derandomize,
                    database=None, suppress_health_check=list(HealthCheck))


def _fuzz_render(capsys, base, opts):
    d, scene, _ = base
    out = d / "r.h5"
    _check(capsys, ["render", scene, "-o", out, "--no-progress", *_argv(opts)], out)


def _fuzz_reconstruct(capsys, base, opts):
    d, _, cap = base
    out = d / "img.npy"
    _check(capsys, ["reconstruct", cap, "-o", out, *_argv(opts)], out)


def _fuzz_noise(capsys, base, opts):
    d, _, cap = base
    out = d / "n.h5"
    _check(capsys, ["noise", cap, "-o", out, *_argv(opts)], out)


@_fuzz(12)
@given(opts=RENDER_OPTS)
def test_fuzz_render_options(capsys, base, opts):
    _fuzz_render(capsys, base, opts)


@_fuzz(25)
@given(opts=RECON_OPTS)
def test_fuzz_reconstruct_options(capsys, base, opts):
    _fuzz_reconstruct(capsys, base, opts)


@_fuzz(25)
@given(opts=NOISE_OPTS)
def test_fuzz_noise_options(capsys, base, opts):
    _fuzz_noise(capsys, base, opts)


@pytest.mark.slow
@_fuzz(300, derandomize=False)
@given(opts=RENDER_OPTS)
def test_fuzz_render_options_long(capsys, base, opts):
    _fuzz_render(capsys, base, opts)


@pytest.mark.slow
@_fuzz(600, derandomize=False)
@given(opts=RECON_OPTS)
def test_fuzz_reconstruct_options_long(capsys, base, opts):
    _fuzz_reconstruct(capsys, base, opts)


@pytest.mark.slow
@_fuzz(600, derandomize=False)
@given(opts=NOISE_OPTS)
def test_fuzz_noise_options_long(capsys, base, opts):
    _fuzz_noise(capsys, base, opts)

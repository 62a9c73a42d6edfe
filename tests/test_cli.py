"""The command line end to end on tiny sizes, and its handling of bad input: exit status 2 with a
one-line error naming the parameter, never a traceback."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from refnlos import api
from refnlos.cli import main

from _cli_helpers import cli, scene_and_capture, tiny_scene
from refnlos.io.hdf5 import read_capture
from refnlos.scene import dumps_toml

ROOT = Path(__file__).resolve().parents[1]
GRID = ["--grid", "24x16", "--extent", "-0.6", "0.6", "-0.5", "0.5"]


def _scene():
    return tiny_scene()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return scene_and_capture(tmp_path_factory.mktemp("cli"), _scene())


def _one_line_error(rc, err, *needles):
    assert rc == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])


# -- commands ---------------------------------------------------------------------------------
def test_render_matches_api(files):
    d, scene, cap_path = files
    cap = read_capture(cap_path)
    ref = api.render(_scene())
    assert cap.samples == 20_000 and cap.H.shape == (8, 400)
    assert np.max(np.abs(cap.H - ref.H)) <= 1e-6 * float(ref.H.max())
    assert cap.metadata["scene_format"] == "refnlos-toml" and cap.metadata["scene_text"]


def test_render_pulse_and_sensor_profiles(files, tmp_path):
    """--pulse-fwhm-m / --sensor-fwhm-m are the API's Gaussian emitter and sensor profiles (same
    H for the same seed); they only move energy in time: the time-integrated H per SPAD equals
    the delta-pulse render's (same spatial paths), while the peak drops."""
    from refnlos.transport.temporal import GaussianProfile

    d, scene, cap_path = files
    out = tmp_path / "pulse.h5"
    assert main(["render", str(scene), "-o", str(out), "--no-progress", "--pulse-fwhm-m", "0.03",
                 "--sensor-fwhm-m", "0.02"]) == 0
    cap = read_capture(out)
    ref = api.render(_scene(), emitter_profile=GaussianProfile(fwhm_m=0.03),
                     sensor_profile=GaussianProfile(fwhm_m=0.02))
    assert np.max(np.abs(cap.H - ref.H)) <= 1e-6 * float(ref.H.max())
    assert "GaussianProfile" in str(cap.metadata["emitter_profile"])
    # The profiles make estimator "auto" resolve to connect: the delta-pulse reference with
    # the same spatial paths is the connect render (the fixture's capture is auto's
    # quadrature + connect).
    assert cap.metadata["estimator_used"] == "connect"
    delta = api.render(_scene(), estimator="connect")
    np.testing.assert_allclose(cap.H.sum(-1), delta.H.sum(-1), rtol=1e-4)
    assert cap.H.max() < 0.8 * delta.H.max()


@pytest.mark.parametrize("ext", [".npy", ".npz", ".h5", ".png"])
def test_reconstruct_outputs(capsys, files, ext):
    d, scene, cap_path = files
    out = d / f"img{ext}"
    rc, stdout, err = cli(capsys, "reconstruct", cap_path, "-o", out, *GRID, "--filter", "none")
    assert rc == 0, err
    assert out.exists() and f"wrote {out}" in stdout
    ref = api.reconstruct(read_capture(cap_path), filter="none", resolution=(24, 16),
                          extent=(-0.6, 0.6, -0.5, 0.5), camera="confocal")
    if ext == ".npy":
        assert np.array_equal(np.load(out), ref.image)
    elif ext == ".npz":
        with np.load(out) as z:
            assert np.array_equal(z["image"], ref.image)
    elif ext == ".h5":
        import h5py

        with h5py.File(out) as f:
            assert np.array_equal(f["image"][()], ref.image)
    else:
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_reconstruct_several_outputs_and_phasor(capsys, files):
    d, scene, cap_path = files
    a, b = d / "p.npy", d / "p.png"
    # The time-gated camera sees the segment at a gate of about |x_l − x_v| (~1 m here; at
    # gate 0 its image is float round-off only). Expected: the API's image of the capture.
    rc, stdout, err = cli(capsys, "reconstruct", cap_path, "-o", a, "-o", b, *GRID,
                          "--filter", "phasor", "--wavelength-m", "0.06", "--camera",
                          "time-gated", "--gate-time-m", "1.0")
    assert rc == 0, err
    img = np.load(a)
    ref = api.reconstruct(read_capture(cap_path), camera="time-gated", gate_time_m=1.0,
                          filter="phasor", wavelength_m=0.06, sigma_m=0.06, resolution=(24, 16),
                          extent=(-0.6, 0.6, -0.5, 0.5)).image
    assert img.shape == (16, 24) and np.all(np.isfinite(img)) and img.max() > 1e-4
    np.testing.assert_allclose(img, ref, rtol=1e-5, atol=1e-6 * ref.max())


def test_run_writes_everything(capsys, files, tmp_path):
    d, scene, _ = files
    rc, stdout, err = cli(capsys, "run", scene, "-o", tmp_path / "out", "--samples", "10000",
                          "--no-progress", *GRID)
    assert rc == 0, err
    for name in ("capture.h5", "image.npz", "image.png", "scene.png"):
        assert (tmp_path / "out" / name).exists(), name
    assert read_capture(tmp_path / "out" / "capture.h5").samples == 10_000


def test_run_process_draws_the_scene_beside_the_render(files, tmp_path):
    """`refnlos run` as a process draws scene.png in a forked child while it renders: the
    picture is pixel for pixel the one drawn in this process, it is announced once, and
    the child is gone when the command returns."""
    from PIL import Image

    from refnlos.plot.scene import save_scene_png

    d, scene, _ = files
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "refnlos", "run", str(scene), "-o", str(out),
                        "--samples", "2000", "--no-progress", *GRID],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.count("scene.png") == 1, p.stdout
    save_scene_png(api.load_scene(scene), tmp_path / "here.png")
    a = np.asarray(Image.open(out / "scene.png"))
    b = np.asarray(Image.open(tmp_path / "here.png"))
    assert a.shape == b.shape and np.array_equal(a, b)
    assert not list(out.glob("*.tmp*")), list(out.iterdir())


def test_noise_photon_budget(capsys, files, tmp_path):
    d, scene, cap_path = files
    out = tmp_path / "noisy.h5"
    rc, stdout, err = cli(capsys, "noise", cap_path, "-o", out, "--photons", "50000",
                          "--jitter-fwhm-ps", "60", "--seed", "1")
    assert rc == 0, err
    n = read_capture(out).H.astype(np.float64)
    assert np.all(n == np.round(n)) and n.min() >= 0           # counts
    assert abs(n.sum() - 50_000) < 5 * np.sqrt(50_000)          # Poisson total


def test_show_info_scenes(capsys, files, tmp_path):
    d, scene, cap_path = files
    rc, stdout, err = cli(capsys, "show", scene, "-o", tmp_path / "s.png")
    assert rc == 0 and (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"
    rc, stdout, err = cli(capsys, "info", cap_path)
    info = json.loads(stdout)
    assert rc == 0 and info["H_shape"] == [8, 400] and info["samples"] == 20_000
    assert info["H_sum"] == pytest.approx(float(read_capture(cap_path).H.astype(float).sum()))
    rc, stdout, err = cli(capsys, "info", scene)
    assert rc == 0 and json.loads(stdout)["n_spads"] == 8
    rc, stdout, err = cli(capsys, "scenes")
    from refnlos.scene.builtin import builtin_names

    assert rc == 0 and stdout.split("\n")[:len(builtin_names())] == list(builtin_names())


def test_live(capsys, files, tmp_path):
    d, scene, _ = files
    out = tmp_path / "live.png"
    rc, stdout, err = cli(capsys, "live", scene, "-o", out, "--samples", "20000",
                          "--batch-size", "5000", *GRID)
    assert rc == 0, err
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert "batch 4:" in stdout                                  # one refresh per batch


# -- bad input ----------------------------------------------------------------------------------
def test_missing_files(capsys, tmp_path):
    rc, out, err = cli(capsys, "render", tmp_path / "nope.toml", "-o", tmp_path / "x.h5")
    _one_line_error(rc, err, "nope.toml")
    rc, out, err = cli(capsys, "reconstruct", tmp_path / "nope.h5", "-o", tmp_path / "x.npy")
    _one_line_error(rc, err, "nope.h5", "no such file")
    rc, out, err = cli(capsys, "info", tmp_path / "nope.h5")
    _one_line_error(rc, err, "nope.h5")


def test_malformed_scene_and_capture(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("scene = [\n", encoding="utf-8")
    rc, out, err = cli(capsys, "render", bad, "-o", tmp_path / "x.h5")
    _one_line_error(rc, err, "bad.toml")
    bad2 = tmp_path / "bad2.toml"
    bad2.write_text(dumps_toml(_scene()).replace("n_bins = 400", "n_bins = -4"), encoding="utf-8")
    rc, out, err = cli(capsys, "render", bad2, "-o", tmp_path / "x.h5")
    _one_line_error(rc, err, "n_bins")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not an hdf5 file")
    rc, out, err = cli(capsys, "reconstruct", junk, "-o", tmp_path / "x.npy")
    _one_line_error(rc, err, "junk.h5")


@pytest.mark.parametrize("args,needle", [
    (["--wavelength-m", "-0.03"], "--wavelength-m"),
    (["--wavelength-m", "abc"], "--wavelength-m"),
    (["--sigma-m", "0"], "--sigma-m"),
    (["--grid", "10xq"], "--grid"),
    (["--grid", "0x16"], "--grid"),
    (["--camera", "pinhole"], "--camera"),
    (["--filter", "phasor", "--wavelength-m", "0.001"], "wavelength_m"),   # below Nyquist
    (["--grid", "100000x100000"], "resolution"),                          # memory
])
def test_bad_reconstruction_parameters(capsys, files, tmp_path, args, needle):
    d, scene, cap_path = files
    rc, out, err = cli(capsys, "reconstruct", cap_path, "-o", tmp_path / "x.npy", *args)
    _one_line_error(rc, err, needle)


def test_bad_render_parameters(capsys, files, tmp_path):
    d, scene, _ = files
    rc, out, err = cli(capsys, "render", scene, "-o", tmp_path / "x.h5", "--samples", "-5")
    _one_line_error(rc, err, "--samples")
    rc, out, err = cli(capsys, "render", scene)
    _one_line_error(rc, err, "-o/--output")


def test_subprocess_error_has_no_traceback(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-m", "refnlos", "reconstruct", str(tmp_path / "x.h5"),
                        "-o", str(tmp_path / "y.npy"), "--grid", "bad"],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=60)
    _one_line_error(p.returncode, p.stderr, "--grid")

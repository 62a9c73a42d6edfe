"""The wheel: built from the checkout, installed into a fresh virtual environment (not editable),
it runs ``refnlos scenes`` and the README main job from another directory.

The venv is created with ``--system-site-packages`` so that the dependencies (drjit, numpy, h5py,
...) need no network; the wheel is installed into it with ``--no-deps``. Python puts the venv's own
site-packages before the system's, so the installed copy shadows any editable install of the
checkout; the test proves it by asserting that ``refnlos.__file__`` lies in the venv. The checkout
is never on the path: the commands run with ``cwd`` in a temporary folder and no ``PYTHONPATH``.

Run time: about 10 s on 2 shared cores (wheel 2 s, venv 4 s, the main job at 2e5 paths 3 s).
"""
from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = 200_000
# The files pip needs to build the wheel (copied, so the build leaves nothing in the checkout).
BUILD_INPUTS = ("pyproject.toml", "setup.py", "MANIFEST.in", "README.md", "refnlos", "scenes")


def _clean_env() -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "REFNLOS_SCENES_DIR", "PYTHONHOME")}
    env["PYTHONNOUSERSITE"] = "1"
    return env


def _local_build_backend() -> bool:
    """Whether the installed setuptools can build a wheel by itself (>= 70.1 has bdist_wheel
    built in; older ones need the ``wheel`` package)."""
    if importlib.util.find_spec("setuptools") is None:
        return False
    import setuptools

    major, minor = (int(p) for p in setuptools.__version__.split(".")[:2])
    return (major, minor) >= (70, 1) or importlib.util.find_spec("wheel") is not None


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory):
    """(wheel path, venv bin folder, run folder) of a wheel installed into a fresh venv."""
    if importlib.util.find_spec("ensurepip") is None:  # Debian's python3 without python3-venv
        pytest.skip("the venv module cannot install pip here (no ensurepip)")
    base = tmp_path_factory.mktemp("wheel")
    src = base / "src"
    src.mkdir()
    for name in BUILD_INPUTS:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "_scenes"))
        else:
            shutil.copy2(p, src / name)
    dist = base / "dist"
    build = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "--disable-pip-version-check",
             "-w", str(dist), str(src)]
    if _local_build_backend():  # offline build; else pip's isolated build (needs PyPI)
        build.insert(4, "--no-build-isolation")
    subprocess.run(build, check=True, env=_clean_env(), timeout=300)
    wheels = list(dist.glob("refnlos-*.whl"))
    assert len(wheels) == 1, wheels
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)],
                   check=True, timeout=300)
    bindir = venv / ("Scripts" if os.name == "nt" else "bin")
    subprocess.run([str(bindir / "python"), "-m", "pip", "install", "-q", "--no-deps",
                    "--no-index", "--disable-pip-version-check", str(wheels[0])],
                   check=True, env=_clean_env(), timeout=300)
    run_dir = base / "elsewhere"
    run_dir.mkdir()
    return wheels[0], bindir, run_dir


def _run(bindir, run_dir, *args, check=True):
    r = subprocess.run([str(bindir / "refnlos"), *args], cwd=run_dir, env=_clean_env(),
                       capture_output=True, text=True, timeout=600)
    if check:
        assert r.returncode == 0, (args, r.stdout, r.stderr)
    return r


def test_wheel_contents(wheel_env):
    """Only the refnlos package, with every built-in scene file and the data they reference."""
    wheel, _, _ = wheel_env
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        top = z.read(next(n for n in names if n.endswith(".dist-info/top_level.txt"))).decode()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"refnlos"}, tops
    assert top.split() == ["refnlos"]
    scenes = ROOT / "scenes"
    want = {f"refnlos/_scenes/{p.relative_to(scenes).as_posix()}"
            for pat in ("*.toml", "data/*") for p in scenes.glob(pat)}
    assert want and want <= set(names), sorted(want - set(names))
    # every file a built-in scene references is in the wheel (e.g. the Bunny's segment list)
    from refnlos.scene.builtin import BUILTIN_FILES

    for f in BUILTIN_FILES.values():
        assert f"refnlos/_scenes/{f}" in names


def test_installed_copy_is_used(wheel_env):
    _, bindir, run_dir = wheel_env
    r = subprocess.run([str(bindir / "python"), "-c",
                        "import refnlos, refnlos.scene.builtin as b; "
                        "print(refnlos.__file__); print(b.scenes_dir())"],
                       cwd=run_dir, env=_clean_env(), capture_output=True, text=True, check=True)
    mod_file, scenes = r.stdout.split("\n")[:2]
    venv = bindir.parent.resolve()
    assert Path(mod_file).resolve().is_relative_to(venv), mod_file
    assert Path(scenes).resolve() == Path(mod_file).resolve().parent / "_scenes"


def test_scenes_and_main_job_from_the_wheel(wheel_env):
    """``refnlos scenes`` lists every built-in; the README main job writes its four files and a
    capture equal to the checkout's render with the same seed."""
    _, bindir, run_dir = wheel_env
    from refnlos.scene.builtin import builtin_names

    r = _run(bindir, run_dir, "scenes")
    assert r.stdout.split("\n")[:len(builtin_names())] == builtin_names()

    _run(bindir, run_dir, "run", "Rotated segment", "--samples", str(SAMPLES), "-o", "out",
         "--no-progress")
    out = run_dir / "out"
    for name in ("capture.h5", "image.npz", "image.png", "scene.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name

    import refnlos

    cap = refnlos.load_capture(out / "capture.h5")
    scene = refnlos.load_scene("Rotated segment")
    assert cap.samples == SAMPLES
    assert cap.H.shape == (scene.spads.n_spads, scene.capture.n_bins)
    assert np.all(np.isfinite(cap.H)) and np.all(cap.H >= 0) and cap.H.sum() > 0
    # Same code, same seed, same backend: the checkout's render reproduces the installed one.
    # Dr.Jit's scatter-adds may run in another order (float32 sums): relative 1e-5 of the
    # largest bin allows ~100 reorderings of float32 rounding (2^-24 ~ 6e-8 each).
    ref = refnlos.render(scene, samples=SAMPLES, progress=False)
    np.testing.assert_allclose(cap.H, ref.H, rtol=0, atol=1e-5 * float(ref.H.max()))
    img = np.load(out / "image.npz")
    nx, ny = scene.reconstruction.resolution
    assert img["image"].shape == (ny, nx) and np.all(np.isfinite(img["image"]))


@pytest.mark.parametrize("command", ["validate", "paper"])
def test_checkout_commands_say_what_they_need(wheel_env, command):
    _, bindir, run_dir = wheel_env
    r = _run(bindir, run_dir, command, check=False)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "needs a source checkout" in lines[0], r.stderr
    assert "Traceback" not in r.stderr

"""Shared helpers of the command-line tests (test_cli, test_hardening, test_cli_fuzz): a tiny
one-segment scene, its scene file and capture, and a runner that returns (exit status, stdout,
stderr)."""
from refnlos.cli import main
from refnlos.scene import dumps_toml
from refnlos.scene.model import CaptureSettings, ReconstructionSettings, Scene, Segment, SpadArray


def tiny_scene(name="cli-tiny", samples=20_000, n_bins=400, resolution=(24, 16), **cap):
    """One vertical segment, 8 SPADs, third bounce only, a small grid (seconds to render)."""
    kw = dict(bounce_min=3, bounce_max=3, n_bins=n_bins, t_start_m=4.8, samples=samples, seed=3)
    kw.update(cap)
    return Scene(name=name, objects=(Segment((0.0, 0.2), (0.0, -0.2)),),
                 spads=SpadArray(count=8), capture=CaptureSettings(**kw),
                 reconstruction=ReconstructionSettings(resolution=resolution,
                                                       extent=(-0.6, 0.6, -0.5, 0.5),
                                                       wavelength_m=0.06, sigma_m=0.06))


def scene_and_capture(folder, scene):
    """Write ``scene`` to folder/tiny.toml and render it to folder/cap.h5 with the CLI."""
    path = folder / "tiny.toml"
    path.write_text(dumps_toml(scene), encoding="utf-8")
    cap = folder / "cap.h5"
    assert main(["render", str(path), "-o", str(cap), "--no-progress"]) == 0
    return folder, path, cap


def cli(capsys, *args):
    """Run the CLI in-process: (exit status, stdout, stderr); argparse errors give their code."""
    try:
        rc = main([str(a) for a in args])
    except SystemExit as e:
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err

"""``refnlos`` command line: a thin layer over :mod:`refnlos.api`.

Commands: ``render``, ``reconstruct``, ``run`` (render + reconstruct + write everything), ``noise``,
``show``, ``info``, ``scenes``, ``live``, ``validate``, ``paper``. ``refnlos COMMAND --help`` explains
every option with its unit. Time is optical path length in metres (0.003 m = 10.007 ps).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import List, Optional

from .options import Backend, Camera, CaptureMode, Estimator, Filter, Interpolation, ToneMap


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block): ``PROG: error: MESSAGE``, exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number")
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive length in metres")
    return v


def _grid(text: str):
    try:
        w, h = text.lower().split("x")
        w, h = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT, e.g. 910x512")
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"{text!r} needs positive width and height")
    return (w, h)


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number")
    if v != v or v in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number")
    return v


def _seconds(text: str) -> float:
    v = _finite_float(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a number of seconds >= 0 (0 "
                                         "disables checkpoints)")
    return v


#: Seeds are unsigned 64-bit integers everywhere (scene files, API, command line).
_SEED_MAX = (1 << 64) - 1


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer")
    if not 0 <= v <= _SEED_MAX:
        raise argparse.ArgumentTypeError(f"{text!r} must be a non-negative 64-bit integer "
                                         f"(0 .. {_SEED_MAX})")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(float(text)) if "e" in text.lower() else int(text)
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer")
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return v


def _option(option) -> dict:
    """``choices`` / ``type`` / ``metavar`` of an option of :mod:`refnlos.options`: the canonical
    names are listed, every alias is accepted and becomes its canonical name."""
    return dict(choices=option.values(), type=option.argparse_type(),
                metavar="{" + ",".join(option.values()) + "}")


def _add_render_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--samples", type=_positive_int, default=None,
                   help="light paths traced per laser spot (default: the scene's capture.samples)")
    p.add_argument("--seed", type=_seed, default=None,
                   help="random seed, 0 .. 2^64-1 (default: the scene's)")
    p.add_argument("--estimator", **_option(Estimator), default=None,
                   help="vicinity: Flatland's capture disc of radius capture_radius_m (biased, "
                        "O(r)); connect: deterministic connection of every hidden vertex to every "
                        "SPAD (unbiased); deterministic: quadrature for the third bounce + "
                        "connection for higher orders; auto: per bounce order the cheapest "
                        "(quadrature for bounce 3, connection for the rest; the default of "
                        "scenes that name none) (default: the scene's)")
    p.add_argument("--rel-error", type=float, default=None, metavar="E",
                   help="stop once the estimated relative standard error of H (rms over SPADs "
                        "of the steady per-SPAD sum, from the spread of the batches) is <= E, "
                        "e.g. 0.01; --samples is then the most paths per spot")
    p.add_argument("--mode", **_option(CaptureMode), default=None,
                   help="capture mode (default: the scene's capture.mode)")
    p.add_argument("--backend", **_option(Backend), default=None,
                   help="Dr.Jit backend (default: $REFNLOS_BACKEND or llvm)")
    p.add_argument("--threads", type=_positive_int, default=None,
                   help="CPU worker threads of the LLVM backend for the whole command: "
                        "render and imaging (default: all cores)")
    p.add_argument("--batch-size", type=_positive_int, default=None,
                   help="paths per kernel launch (default: automatic)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--pulse-fwhm-m", type=_positive_float, default=None,
                   help="laser pulse: a Gaussian emitter time profile of this FWHM (OPL metres, "
                        "0.003 m = 10.007 ps), sampled inside the path integral (default: a "
                        "delta pulse)")
    p.add_argument("--sensor-fwhm-m", type=_positive_float, default=None,
                   help="sensor impulse response (jitter): a Gaussian of this FWHM (OPL metres), "
                        "sampled per deposit (default: an ideal sensor)")


def _add_recon_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--camera", **_option(Camera), default=None,
                   help="camera model (default: the scene's reconstruction.camera, else confocal)")
    p.add_argument("--filter", **_option(Filter), default=None,
                   help="filter: none, laplacian (3x3 on the image), log (Laplacian of Gaussian on "
                        "the image), phasor (phasor-field virtual illumination on H)")
    p.add_argument("--wavelength-m", type=_positive_float, default=None,
                   help="phasor virtual wavelength in metres (default 0.03)")
    p.add_argument("--sigma-m", type=_positive_float, default=None,
                   help="phasor Gaussian envelope sigma in metres (default 0.03)")
    p.add_argument("--cycles", type=_positive_float, default=None,
                   help="phasor envelope in cycles as tal defines it: sigma = cycles*wavelength/6 "
                        "(overrides --sigma-m)")
    p.add_argument("--grid", type=_grid, default=None,
                   help="voxel grid WIDTHxHEIGHT (default 910x512)")
    p.add_argument("--extent", type=_finite_float, nargs=4, metavar=("X0", "X1", "Y0", "Y1"),
                   default=None, help="grid extent in metres (default -1.78 1.78 -1 1)")
    p.add_argument("--gate-time-m", type=_finite_float, default=None,
                   help="time-gated camera gate t_g (OPL metres, default 0)")
    p.add_argument("--interpolation", **_option(Interpolation), default="linear",
                   help="reading H between bins: linear (default) or nearest (Flatland)")
    p.add_argument("--tone", **_option(ToneMap), default="linear",
                   help="PNG tone mapping (the float image is never tone mapped)")
    p.add_argument("--overlay", default=None, metavar="CONFIG",
                   help="draw this scene's geometry over the PNG")


def _add_dask_options(p: argparse.ArgumentParser) -> None:
    """--scheduler / --workers of render and run: the batches as Dask tasks, summed in batch
    order here (bitwise the H of one machine, docs/distributed.md); same meaning as in
    `refnlos compare`."""
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="trace the batches on an existing Dask scheduler, e.g. "
                        "tcp://127.0.0.1:8786 (docs/distributed.md)")
    p.add_argument("--workers", type=int, default=None,
                   help="trace the batches on a LocalCluster of this many worker processes "
                        "(one thread each; 0 or absent: no Dask)")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="refnlos",
        description="Reference 2D transient light transport and NLOS imaging. Lengths in metres; "
                    "time as optical path length (OPL) in metres.")
    ap.add_argument("--version", action="store_true", help="print the version and exit")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("render", help="trace light paths and write the capture H (tal HDF5)",
                       description="Render the NLOS capture of CONFIG (a refnlos .toml, a "
                                   "Flatland .json or a built-in scene name) into a tal-format "
                                   "HDF5 file. Ctrl-C, SIGTERM or SIGHUP stops after the running "
                                   "batch and keeps the correctly normalised result so far, "
                                   "marked \"interrupted\": true (exit status 128 + the "
                                   "signal: 130, 143, 129). A scene without a relay wall has "
                                   "no capture: give only --fluence.")
    p.add_argument("config", help="scene: .toml, Flatland .json or built-in name (see "
                                  "`refnlos scenes`)")
    p.add_argument("-o", "--output", default=None,
                   help="output capture file (.h5); required unless the scene has no relay "
                        "wall and only --fluence is written")
    _add_render_options(p)
    p.add_argument("--checkpoint-s", type=_seconds, default=60.0,
                   help="write the running estimate to OUTPUT every this many seconds (default "
                        "60; 0 disables)")
    p.add_argument("--resume", action="store_true",
                   help="continue a checkpointed/interrupted OUTPUT up to --samples")
    p.add_argument("--fluence", default=None, metavar="IMAGE",
                   help="also write the steady-state fluence picture (.png) or time-gated "
                        "frames (.gif/.mp4) of the scene")
    _add_dask_options(p)

    p = sub.add_parser("reconstruct", help="image the hidden scene from a capture file",
                       description="Backproject / filter a capture (tal HDF5) onto a voxel grid.")
    p.add_argument("input", help="capture file (.h5, tal format)")
    p.add_argument("-o", "--output", required=True, action="append",
                   help="output image: .npy (float), .npz/.h5 (float + grid + parameters), .png "
                        "(a figure: metre axes, colour bar, relay wall, SPADs and laser spot); "
                        "repeat for several")
    _add_recon_options(p)
    p.add_argument("--backend", **_option(Backend), default=None, help="Dr.Jit backend")
    p.add_argument("--raw", action="store_true",
                   help="write .png outputs as the bare Flatland-style picture (one pixel per "
                        "voxel, 'hot', normalised by the maximum, no axes) instead of the figure")

    p = sub.add_parser("run", help="render + reconstruct a scene, writing capture, image and PNG",
                       description="The main job: render CONFIG, reconstruct it with the scene's "
                                   "reconstruction settings (overridable), write OUTDIR/"
                                   "capture.h5, OUTDIR/image.npz, OUTDIR/image.png (a figure: "
                                   "metre axes, colour bar with quantity and unit, relay wall, "
                                   "SPADs, laser spot, the region behind the wall hatched), "
                                   "OUTDIR/image_raw.png (the bare Flatland-style picture) and "
                                   "OUTDIR/scene.png.")
    p.add_argument("config", help="scene: .toml, Flatland .json or built-in name")
    p.add_argument("-o", "--output", required=True, help="output folder")
    _add_render_options(p)
    _add_recon_options(p)
    p.add_argument("--raw", action="store_true",
                   help="write image.png as the bare Flatland-style picture (no figure, no "
                        "image_raw.png)")
    _add_dask_options(p)

    p = sub.add_parser("noise", help="apply sensor noise (jitter, Poisson, dark counts, pile-up)",
                       description="Read a capture, apply SPAD noise, write a new capture.")
    p.add_argument("input", help="capture file (.h5)")
    p.add_argument("-o", "--output", required=True, help="output capture file (.h5)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--jitter-fwhm-m", type=_finite_float, default=None,
                   help="Gaussian time jitter FWHM in OPL metres (0.05 m = 167 ps)")
    g.add_argument("--jitter-fwhm-ps", type=_finite_float, default=None,
                   help="Gaussian time jitter FWHM in picoseconds")
    p.add_argument("--photons", type=_finite_float, default=None,
                   help="total photon budget M_p: counts = Poisson(M_p * H / sum H)")
    p.add_argument("--dark-counts", type=_finite_float, default=0.0,
                   help="mean dark/ambient counts per bin per SPAD (Poisson)")
    p.add_argument("--pileup-cycles", type=_finite_float, default=None,
                   help="laser cycles for the first-photon pile-up model (default: no pile-up)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed, 0 .. 2^64-1")

    p = sub.add_parser("show", help="draw a scene (geometry, wall, SPADs, devices) to a PNG")
    p.add_argument("config", help="scene: .toml, Flatland .json or built-in name")
    p.add_argument("-o", "--output", required=True, help="output .png")

    p = sub.add_parser("info", help="describe a capture file (.h5) or a scene")
    p.add_argument("file", help="capture .h5, scene .toml/.json or built-in name")

    sub.add_parser("scenes", help="list the built-in scenes")

    p = sub.add_parser("cache", help="show or empty refnlos's set-up cache on disk",
                       description="The set-up cache keeps what a render's set-up computed "
                       "for a geometry (direction cells, shadow tables, the bounce-3 quadrature "
                       "H, the thinning pilot), keyed by a SHA-1 of the exact inputs and of the "
                       "engine (refnlos version and the source of refnlos/transport, materials, "
                       "runtime), so a changed scene, option or version never reads an old "
                       "entry. Folder: $REFNLOS_SETUP_CACHE_DIR, else $XDG_CACHE_HOME/refnlos/"
                       "setup, else ~/.cache/refnlos/setup ('off' turns it off); at most "
                       "$REFNLOS_SETUP_CACHE_MAX_MB (default 512) MB, least recently used "
                       "removed. Validation and benchmarks do not read it. A comparison "
                       "study's result cache is its own --cache folder.")
    p.add_argument("action", choices=("info", "clear"), help="info: where it is, what it "
                   "holds; clear: remove every file of it")
    p.add_argument("--json", action="store_true", help="info as JSON")

    p = sub.add_parser("live", help="progressive render + reconstruction, refreshing an image",
                       description="Render CONFIG in batches and rewrite OUTPUT (a .png) with the "
                                   "reconstruction of the running estimate after each batch.")
    p.add_argument("config", help="scene: .toml, Flatland .json or built-in name")
    p.add_argument("-o", "--output", required=True, help="image refreshed after each batch (.png)")
    _add_render_options(p)
    _add_recon_options(p)

    p = sub.add_parser("studio", help="edit a scene in the browser and watch it reconstruct live",
                       description="Serve the studio page on a local port and print its URL: "
                                   "edit CONFIG (geometry, devices, capture and reconstruction "
                                   "settings) and see H and the reconstruction after every batch.")
    p.add_argument("config", nargs="?", default=None,
                   help="scene: .toml, Flatland .json or built-in name (default: Bunny)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0 = any free)")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1; beyond loopback every "
                        "request needs the token of the printed URL)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="also accept this name in the Host header (repeat; '.example.org' "
                        "accepts its subdomains), e.g. the name of a reverse proxy; loopback "
                        "names and, beyond loopback, the machine's names and addresses are "
                        "accepted anyway")
    p.add_argument("--token", default=None,
                   help="the token requests must carry (16-256 characters of A-Za-z0-9_.~-; "
                        "default: a random one beyond loopback, none on loopback)")
    p.add_argument("--memory-budget", default=None, metavar="SIZE",
                   help="memory all tabs together may plan to use, e.g. 4GiB, 512MB or 25%% "
                        "(of the machine; default 50%%)")

    p = sub.add_parser("validate", help="run the validation suite and write its report")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="the fast subset (default)")
    g.add_argument("--full", action="store_true", help="every case at full sample counts")
    p.add_argument("-o", "--output", default="validation/report", help="report folder")
    p.add_argument("--case", action="append", default=None, help="run only this case (repeat)")
    p.add_argument("--compare", default=None, metavar="BASE.json",
                   help="a baseline results.json of an earlier run: flag the cases whose "
                        "metric moved beyond its own noise toward failing (exit 1), also "
                        "inside the tolerance (docs/regression.md)")

    p = sub.add_parser("paper", help="reproduce the Flatland paper's figures")
    p.add_argument("--figure", action="append", default=None,
                   help="only this figure, e.g. fig6 (repeat)")
    p.add_argument("-o", "--output", default="docs/paper", help="gallery folder")
    p.add_argument("--samples-scale", type=float, default=1.0,
                   help="multiply every configuration's sample count (e.g. 0.1 for a preview)")

    p = sub.add_parser("compare", help="run a method-comparison study (Dask) and its report",
                       description="Run every cell (scene x capture x sensor x seed x method) "
                                   "of a study TOML file (docs/comparison/README.md) on Dask; "
                                   "write OUTDIR/results.parquet, results.csv and README.md.")
    p.add_argument("study", nargs="?", default=None, help="study file (.toml)")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler, e.g. tcp://127.0.0.1:8786 (default: a "
                        "LocalCluster)")
    p.add_argument("--workers", type=int, default=None,
                   help="LocalCluster worker processes (default: CPU count; 0: no Dask)")
    p.add_argument("--resume", action="store_true", help="skip the cells already finished")
    p.add_argument("--cache", default=None, metavar="DIR",
                   help="render cache folder (default $REFNLOS_CACHE_DIR or "
                        "~/.cache/refnlos/renders)")
    p.add_argument("--cell-timeout", type=float, default=None, metavar="S",
                   help="time limit of one cell in seconds (default: the study's [study] "
                        "cell_timeout_s, 600); longer cells are recorded as 'timeout' and "
                        "their worker is restarted")
    p.add_argument("--report-only", action="store_true",
                   help="only regenerate OUTDIR/README.md and plots from OUTDIR's table")
    p.add_argument("--baseline", default=None, metavar="OLD/results.parquet",
                   help="an earlier run's table: flag per method and metric (and scene) the "
                        "changes whose bootstrap interval excludes zero; worse exits 1; writes "
                        "OUTDIR/baseline.md (docs/regression.md)")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")

    p = sub.add_parser("dataset", help="generate captures + ground truth in HDF5 shards",
                       description="Render N scenes (a family of refnlos.compare.families, a "
                                   "user generator package.module:function or scene files) "
                                   "with their ground truth into OUTDIR/shard-NNNNN.h5, the "
                                   "spec in OUTDIR/dataset.json (docstring of "
                                   "refnlos/compare/dataset.py). A rerun of the same spec "
                                   "resumes; another spec is refused unless --overwrite.")
    p.add_argument("spec", help="dataset spec (.toml)")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="OUTDIR holds a dataset of another spec: delete its dataset.json and "
                        "shards first, then write this one")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="Dask scheduler")
    p.add_argument("--workers", type=int, default=None, help="LocalCluster workers (0: no Dask)")
    p.add_argument("--cache", default=None, metavar="DIR", help="render cache folder")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")

    from .bench.cli import add_parser as add_bench_parser

    add_bench_parser(sub)   # refnlos bench run | compare | continuous | history | ...

    from .io.flatland_cli import add_cli_parsers as add_flatland_parsers

    add_flatland_parsers(sub)   # refnlos import-flatland | export-flatland
    return ap


# ------------------------------------------------------------------------------------------------
def _render_kwargs(args) -> dict:
    kw = dict(samples=args.samples, seed=args.seed, estimator=args.estimator, mode=args.mode,
              backend=args.backend, batch_size=args.batch_size, threads=args.threads,
              progress=not args.no_progress, rel_error=getattr(args, "rel_error", None))
    if getattr(args, "pulse_fwhm_m", None) is not None or getattr(args, "sensor_fwhm_m", None):
        from .transport.temporal import GaussianProfile

        if args.pulse_fwhm_m is not None:
            kw["emitter_profile"] = GaussianProfile(fwhm_m=args.pulse_fwhm_m)
        if args.sensor_fwhm_m is not None:
            kw["sensor_profile"] = GaussianProfile(fwhm_m=args.sensor_fwhm_m)
    return {k: v for k, v in kw.items() if v is not None}


#: Scene-model field of each command-line option (for messages naming the option).
_FIELD_OPTIONS = {
    "capture.samples": "--samples", "capture.seed": "--seed", "capture.estimator": "--estimator",
    "capture.mode": "--mode", "capture.rel_error": "--rel-error",
    "reconstruction.camera": "--camera",
    "reconstruction.filter": "--filter", "reconstruction.wavelength_m": "--wavelength-m",
    "reconstruction.sigma_m": "--sigma-m", "reconstruction.resolution": "--grid",
    "reconstruction.extent": "--extent", "reconstruction.gate_time_m": "--gate-time-m",
}


def _recon_overrides(args) -> dict:
    over = dict(camera=getattr(args, "camera", None), filter=getattr(args, "filter", None),
                wavelength_m=getattr(args, "wavelength_m", None),
                sigma_m=getattr(args, "sigma_m", None),
                resolution=tuple(args.grid) if getattr(args, "grid", None) else None,
                extent=tuple(args.extent) if getattr(args, "extent", None) else None,
                gate_time_m=getattr(args, "gate_time_m", None))
    return {k: v for k, v in over.items() if v is not None}


def _validated_overrides(scene, args):
    """``scene`` with the command-line overrides applied to its model, checked by the scene
    validator (the same rules and messages as in a scene file); raises CLIError naming the
    option."""
    import dataclasses

    from .scene.errors import SceneError
    from .scene.model import ReconstructionSettings, Scene
    from .scene.validate import validate_reconstruction, validate_scene

    cap_over = {k: getattr(args, k, None) for k in ("samples", "seed", "estimator", "mode",
                                                     "rel_error")}
    cap_over = {k: v for k, v in cap_over.items() if v is not None}
    rec_over = _recon_overrides(args)
    try:
        if isinstance(scene, Scene):
            new = dataclasses.replace(
                scene, capture=dataclasses.replace(scene.capture, **cap_over),
                reconstruction=dataclasses.replace(scene.reconstruction, **rec_over))
            validate_scene(new, check_objects=False)
            return new
        rec = dataclasses.replace(scene or ReconstructionSettings(), **rec_over)
        validate_reconstruction(rec)
        return rec
    except SceneError as e:
        e.file = None
        e.args = (e._render(),)
        opt = _FIELD_OPTIONS.get(e.field or "")
        key = (e.field or "").split(".")[-1]
        if opt is not None and key in {**cap_over, **rec_over}:
            raise CLIError(f"{opt}: {e}") from None
        raise


def _recon_kwargs(args, scene=None) -> dict:
    from . import api

    kw = api.reconstruction_kwargs(scene.reconstruction) if scene is not None else {}
    if scene is None:
        from .scene.model import ReconstructionSettings

        kw = api.reconstruction_kwargs(ReconstructionSettings())
    over = dict(camera=args.camera, filter=args.filter, wavelength_m=args.wavelength_m,
                sigma_m=args.sigma_m, cycles=args.cycles, resolution=args.grid,
                extent=tuple(args.extent) if args.extent else None,
                gate_time_m=args.gate_time_m, interpolation=args.interpolation,
                backend=getattr(args, "backend", None))
    kw.update({k: v for k, v in over.items() if v is not None})
    return kw


def _scene_from_capture(capture):
    """The scene embedded in a capture file's metadata, or None."""
    text = capture.metadata.get("scene_text")
    fmt = capture.metadata.get("scene_format")
    if not text:
        return None
    try:
        if fmt == "flatland-json":
            from .scene.flatland_json import loads_flatland_json

            return loads_flatland_json(text, source="<embedded scene>")
        from .scene.toml_io import loads_toml

        return loads_toml(text, source="<embedded scene>")
    except Exception:  # an embedded scene we cannot read only loses the defaults
        return None


def _input_file(config) -> Optional[str]:
    """``config`` when it names an existing file (not a built-in scene name)."""
    return str(config) if config is not None and Path(config).is_file() else None


def _check_finite_image(rec, what: str = "reconstruction") -> None:
    import numpy as np

    img = np.asarray(rec.image)
    bad = int(img.size - np.count_nonzero(np.isfinite(img)))
    if bad:
        raise CLIError(f"the {what} has {bad} of {img.size} NaN or infinite voxels (nothing "
                       "written); check --extent / --grid / --wavelength-m against the capture")


def _write_images(paths: List[str], rec, tone: str, overlay_scene=None, *, setup=None,
                  raw: bool = False) -> None:
    """Data files as ``save_image``; ``.png`` as the figure of :mod:`refnlos.plot.outputs`
    (``setup``: the capture / scene whose wall, SPADs and laser spot are drawn), or the bare
    picture with ``raw``."""
    from .plot.outputs import write_image_files

    _check_finite_image(rec)
    write_image_files(paths, rec, tone=tone, overlay_scene=overlay_scene, setup=setup, raw=raw)


def _locks(paths):
    """One ExitStack holding the writer lock of every path
    (:func:`refnlos.io._atomic.output_locks`)."""
    from .io._atomic import output_locks

    return output_locks(paths)


def _interrupted_status(meta) -> int:
    import signal

    from .checkpointing import exit_status_for

    name = meta.get("interrupted_by") or "SIGINT"
    try:
        return exit_status_for(getattr(signal, name))
    except (AttributeError, TypeError):
        return 130


def cmd_render(args) -> int:
    from . import api
    from .checkpointing import render_to_file
    from .io.paths import CAPTURE_SUFFIXES, FLUENCE_SUFFIXES, check_output_file

    source = _input_file(args.config)
    scene = api.load_scene(args.config)
    _validated_overrides(scene, args)
    if scene.wall is None:
        if args.output is not None or not args.fluence:
            raise CLIError(
                f"scene {scene.name!r} has no relay wall (it is not an NLOS scene): there is "
                f"no capture to render; draw its light with `refnlos render "
                f"\"{args.config}\" --fluence picture.png` (or .gif/.mp4 for time gates)")
    elif args.output is None:
        raise CLIError("-o/--output is required: the capture file (.h5) to write")
    if args.output is not None:
        check_output_file(args.output, suffixes=CAPTURE_SUFFIXES, what="a capture",
                          inputs=[source])
    if args.fluence:
        check_output_file(args.fluence, suffixes=FLUENCE_SUFFIXES,
                          what="a fluence picture (.png) or time-gated frames",
                          inputs=[source, args.output], option="--fluence")
    status = 0
    if args.output is not None and _dask_wanted(args):
        text, fmt = api.scene_source_text(args.config)
        cap = _render_file_on_dask(scene, args, text, fmt)
    elif args.output is not None:
        text, fmt = api.scene_source_text(args.config)
        cap = render_to_file(scene, args.output, scene_text=text, scene_format=fmt,
                             checkpoint_s=args.checkpoint_s, resume=args.resume,
                             **_render_kwargs(args))
    if args.output is not None:
        done = cap.metadata.get("interrupted") and cap.metadata.get("partial", True)
        state = (f" (interrupted by {cap.metadata.get('interrupted_by', 'SIGINT')}: partial "
                 f"result of {cap.samples} of {cap.metadata.get('samples_requested', '?')} "
                 "paths; continue with --resume)") if done else ""
        print(f"wrote {args.output}: H {cap.H.shape}, {cap.samples} paths per laser spot{state}")
        if done:
            return _interrupted_status(cap.metadata)
    if args.fluence:
        with _locks([args.fluence]):
            _write_fluence(scene, args)
    return status


def _dask_wanted(args) -> bool:
    """--scheduler or --workers N >= 1 given (checked: not both, N >= 0)."""
    workers, scheduler = getattr(args, "workers", None), getattr(args, "scheduler", None)
    if workers is not None and not 0 <= workers <= 1024:
        raise CLIError(f"--workers: {workers} must be in [0, 1024] (LocalCluster worker "
                       "processes on this machine; 0: no Dask; a larger cluster: --scheduler)")
    if scheduler is not None and workers:
        raise CLIError("--workers: give either --scheduler (its workers trace the batches) or "
                       "--workers (a LocalCluster), not both")
    return scheduler is not None or bool(workers)


def _dask_client(args):
    """A context giving the Dask client of --scheduler / --workers (the helper of `refnlos
    compare`); a LocalCluster of ours is closed at the end."""
    import contextlib

    from .compare.execute import _client

    @contextlib.contextmanager
    def ctx():
        try:
            client, cluster = _client(args.scheduler, args.workers)
        except ValueError as e:
            raise CLIError(str(e)) from None
        try:
            yield client
        finally:
            client.close()
            if cluster is not None:
                cluster.close()

    return ctx()


def _render_file_on_dask(scene, args, text, fmt):
    """`refnlos render --workers/--scheduler`: the batches on Dask, a checkpoint of the
    batches beside OUTPUT (OUTPUT.batches.npz, removed when the render is complete) that
    --resume continues on any cluster size, bitwise the H of one machine."""
    import os

    from . import api
    from .checkpointing import RenderInterrupted, stop_signals_raise

    ck = str(args.output) + ".batches.npz"
    with _locks([args.output]), stop_signals_raise():
        if not args.resume and os.path.exists(ck):
            os.remove(ck)
        elif args.resume and not os.path.exists(ck):
            raise CLIError(f"--resume: {ck} does not exist (a render with --workers / "
                           "--scheduler keeps its finished batches there)")
        with _dask_client(args) as client:
            kw = _render_kwargs(args)
            cap = api.render(scene, client=client, checkpoint=ck,
                             checkpoint_s=args.checkpoint_s, **kw)
        if cap.metadata.get("interrupted") and cap.samples == 0:
            import signal

            raise RenderInterrupted(getattr(signal, cap.metadata.get("interrupted_by",
                                                                     "SIGINT")))
        cap.metadata.update(scene_text=text or "", scene_format=fmt or "",
                            samples_requested=int(args.samples or scene.capture.samples))
        api.save_capture(args.output, cap)
        if not cap.metadata.get("interrupted"):
            os.remove(ck)
    return cap


def _write_fluence(scene, args) -> None:
    import numpy as np

    from . import api

    out = args.fluence
    video = out.lower().endswith((".gif", ".mp4"))
    kw = {k: v for k, v in dict(samples=args.samples, seed=args.seed, backend=args.backend,
                                threads=args.threads).items() if v is not None}
    if video:
        c = scene.capture
        kw["time_gates"] = np.linspace(c.t_start_m, c.t_start_m + c.n_bins * c.delta_t_m, 64,
                                       endpoint=False)
    fl = api.render_fluence(scene, **kw)
    if not np.all(np.isfinite(fl)):
        raise CLIError("--fluence: the fluence picture is not finite (nothing written)")
    if video:
        from .io.images import save_video

        save_video(out, fl)
    else:
        api.save_image(out, fl, tone="log")
    print(f"wrote {out}")


def cmd_reconstruct(args) -> int:
    from . import api
    from .io.paths import IMAGE_SUFFIXES, check_output_file

    for out in args.output:
        check_output_file(out, suffixes=IMAGE_SUFFIXES, what="an image",
                          inputs=[args.input, args.overlay])
    if len(set(map(str, args.output))) != len(args.output):
        raise CLIError("-o: the same output file is given twice")
    _validated_overrides(None, args)
    with _locks(args.output):
        cap = api.load_capture(args.input)
        scene = _scene_from_capture(cap)
        overlay = api.load_scene(args.overlay) if args.overlay else None
        rec = api.reconstruct(cap, **_recon_kwargs(args, scene))
        from .plot.setup import setup_of

        _write_images(args.output, rec, args.tone, overlay, setup=setup_of(cap, scene),
                      raw=args.raw)
    return 0


def cmd_run(args) -> int:
    from . import api
    from .checkpointing import stop_signals_raise
    from .io.paths import check_output_folder

    source = _input_file(args.config)
    scene = api.load_scene(args.config)
    if scene.wall is None:
        raise CLIError(f"scene {scene.name!r} has no relay wall (it is not an NLOS scene): "
                       f"nothing to capture or reconstruct; draw its light with `refnlos "
                       f"render \"{args.config}\" --fluence picture.png`")
    _validated_overrides(scene, args)
    out = check_output_folder(args.output, inputs=[source])
    overlay = api.load_scene(args.overlay) if args.overlay else None
    from .plot.outputs import RunPictures

    with _locks([out / "capture.h5"]), \
            RunPictures(scene, out, overlay_scene=overlay, raw=args.raw) as pictures:
        text, fmt = api.scene_source_text(args.config)
        # scene.png from the set-up cache, or drawn beside the render by a forked picture
        # worker that then also draws image.png (refnlos/plot/outputs.py)
        pictures.start()
        try:
            with stop_signals_raise():
                if _dask_wanted(args):
                    with _dask_client(args) as client:
                        cap = api.render(scene, client=client, **_render_kwargs(args))
                else:
                    cap = api.render(scene, interruptible=True, **_render_kwargs(args))
        finally:
            pictures.scene_done()
        cap.metadata.update(scene_text=text, scene_format=fmt)
        partial = bool(cap.metadata.get("interrupted"))
        if partial and cap.samples == 0:
            raise KeyboardInterrupt  # stopped before the first batch: nothing to keep
        api.save_capture(out / "capture.h5", cap)
        note = (f" (interrupted by {cap.metadata.get('interrupted_by', 'SIGINT')}: partial "
                "result)") if partial else ""
        print(f"wrote {out / 'capture.h5'}: H {cap.H.shape}, {cap.samples} paths per laser "
              f"spot, {cap.metadata.get('elapsed_s', float('nan')):.2f} s{note}")
        rec = api.reconstruct(cap, **_recon_kwargs(args, scene))
        _check_finite_image(rec)
        from .plot.setup import setup_of

        pictures.write_images(rec, tone=args.tone, setup=setup_of(cap, scene))
    if partial:
        print(f"refnlos run: interrupted: {out} holds a partial result ({cap.samples} paths "
              "per laser spot)", file=sys.stderr)
        return _interrupted_status(cap.metadata)
    return 0


def cmd_live(args) -> int:
    from . import api
    from .io.paths import IMAGE_SUFFIXES, check_output_file

    source = _input_file(args.config)
    check_output_file(args.output, suffixes=IMAGE_SUFFIXES, what="an image", inputs=[source])
    scene = api.load_scene(args.config)
    _validated_overrides(scene, args)
    overlay = api.load_scene(args.overlay) if args.overlay else None  # before any work
    kw = _render_kwargs(args)
    kw["progress"] = False
    recon_kw = _recon_kwargs(args, scene)
    from .imaging import progressive

    n = 0
    with _locks([args.output]):
        for rec in progressive(api.render_progressive(scene, **kw), **recon_kw):
            _check_finite_image(rec)
            api.save_image(args.output, rec, tone=args.tone, overlay=overlay)
            n += 1
            print(f"\rbatch {n}: {rec.params.get('samples', '?')} paths -> {args.output}",
                  end="", flush=True)
    print()
    return 0


#: noise: library parameter name -> command-line option.
_NOISE_OPTIONS = {"jitter_fwhm_m": "--jitter-fwhm-m", "jitter_fwhm_ps": "--jitter-fwhm-ps",
                  "photons": "--photons", "dark_counts_per_bin": "--dark-counts",
                  "pileup_cycles": "--pileup-cycles", "seed": "--seed"}
#: Largest mean count per bin accepted by noise (refnlos.noise.MAX_COUNTS).
_MAX_COUNTS = 1e15


def cmd_noise(args) -> int:
    import re

    import numpy as np

    from . import api
    from .io.paths import CAPTURE_SUFFIXES, check_output_file
    from .noise import MAX_COUNTS as _MAX_COUNTS

    for name, opt, hi in (("jitter_fwhm_m", "--jitter-fwhm-m", 1e6),
                          ("jitter_fwhm_ps", "--jitter-fwhm-ps", 1e12),
                          ("photons", "--photons", _MAX_COUNTS),
                          ("dark_counts", "--dark-counts", _MAX_COUNTS),
                          ("pileup_cycles", "--pileup-cycles", 1e12)):
        v = getattr(args, name)
        if v is not None and not 0 <= v <= hi:
            raise CLIError(f"{opt} {v:g}: must be a number in [0, {hi:g}]")
    if args.pileup_cycles is not None and (args.pileup_cycles < 1
                                           or args.pileup_cycles != int(args.pileup_cycles)):
        raise CLIError(f"--pileup-cycles {args.pileup_cycles:g}: must be an integer >= 1")
    check_output_file(args.output, suffixes=CAPTURE_SUFFIXES, what="a capture",
                      inputs=[args.input])
    with _locks([args.output]):
        cap = api.load_capture(args.input)
        try:
            noisy = api.add_noise(cap, jitter_fwhm_m=args.jitter_fwhm_m,
                                  jitter_fwhm_ps=args.jitter_fwhm_ps, photons=args.photons,
                                  dark_counts_per_bin=args.dark_counts,
                                  pileup_cycles=args.pileup_cycles, seed=args.seed)
        except ValueError as e:
            msg = str(e)
            for name, opt in _NOISE_OPTIONS.items():
                msg = re.sub(rf"^{name}\b", opt, msg)
            raise CLIError(msg) from None
        if not np.all(np.isfinite(noisy.H)):
            raise CLIError("the noisy capture has NaN or infinite counts (nothing written); "
                           "lower --photons / --dark-counts")
        api.save_capture(args.output, noisy)
    print(f"wrote {args.output}")
    return 0


def cmd_show(args) -> int:
    from . import api
    from .io.paths import check_output_file
    from .plot.scene import save_scene_png

    source = _input_file(args.config)
    check_output_file(args.output, suffixes=(".png", ".pdf", ".svg", ".jpg", ".jpeg"),
                      what="a scene picture", inputs=[source])
    scene = api.load_scene(args.config)
    with _locks([args.output]):
        save_scene_png(scene, args.output)
    print(f"wrote {args.output}")
    return 0


def cmd_info(args) -> int:
    from . import api

    path = Path(args.file)
    if path.suffix.lower() in (".h5", ".hdf5"):
        from .io.hdf5 import H_stats, read_capture

        cap = read_capture(path, header_only=True)
        H = cap.H
        info = {
            "file": str(path), "mode": cap.mode, "H_shape": list(H.shape),
            "n_spads": cap.n_spads, "n_lasers": cap.n_lasers, "n_bins": cap.n_bins,
            "delta_t_m": cap.delta_t_m, "t_start_m": cap.t_start_m,
            "t_end_m": cap.t_start_m + cap.n_bins * cap.delta_t_m,
            "first_and_last": cap.first_and_last,
            "laser_origin": cap.laser_origin.tolist(), "sensor_origin": cap.sensor_origin.tolist(),
        }
        info.update({k: v for k, v in cap.metadata.items()
                     if k not in ("scene_text", "render_fingerprint")})
        info["samples"] = cap.samples  # the file's total (also after --resume)
        stats = H_stats(path)
        if stats is None:
            info["H_sum"] = info["H_max"] = "not computed (H is larger than 1 GiB)"
        else:
            info.update(stats)
    else:
        scene = api.load_scene(args.file)
        from .scene.geometry import flatten_scene

        soup = flatten_scene(scene)
        info = {"name": scene.name, "objects": len(scene.objects), "segments": len(soup),
                "materials": [type(m).__name__ for m in soup.materials],
                "nlos": scene.is_nlos, "n_spads": scene.spads.n_spads,
                "capture": {k: v for k, v in scene.capture.__dict__.items()},
                "reconstruction": scene.reconstruction.__dict__}
    print(json.dumps(info, indent=2, default=str))
    sys.stdout.flush()
    return 0


def cmd_scenes(args) -> int:
    from .scene.builtin import builtin_names

    for name in builtin_names():
        print(name)
    return 0


def cmd_cache(args) -> int:
    import json as _json

    from .runtime import disk_cache

    if args.action == "clear":
        n = disk_cache.clear()
        d = disk_cache.cache_dir()
        print(f"set-up cache {'off' if d is None else d}: removed {n} files")
        return 0
    st = disk_cache.info()
    if args.json:
        print(_json.dumps(st, indent=1))
        return 0
    if not st["enabled"]:
        print(f"set-up cache: off (${st['env']})")
        return 0
    print(f"set-up cache: {st['folder']}")
    print(f"  {st['files']} files, {st['bytes'] / (1 << 20):.1f} MB of at most "
          f"{st['max_bytes'] / (1 << 20):.0f} MB (least recently used removed beyond)")
    for kind, k in sorted(st["kinds"].items()):
        print(f"  {kind}: {k['files']} files, {k['bytes'] / (1 << 20):.2f} MB")
    print(f"  engine fingerprint {st['engine_fingerprint'][:12]} (entries of other versions "
          "are never read)")
    return 0


def cmd_studio(args) -> int:
    from .studio import serve  # imports the web stack only for this command

    from .studio.budget import parse_size

    try:
        budget = None if args.memory_budget is None else parse_size(args.memory_budget)
        return serve(args.config, host=args.host, port=args.port,
                     allow_hosts=args.allow_host, token=args.token, memory_budget=budget)
    except (OSError, ValueError) as e:
        raise CLIError(str(e)) from None


def _checkout_module(name: str, command: str):
    """Import ``validation.<name>`` from the refnlos source checkout this package runs from.

    The validation suite and the Flatland article data live in the checkout (``validation/``,
    ``scenes/flatland/``), not in the installed package; outside a checkout this raises
    :class:`CLIError` with one line saying what the command needs.
    """
    import importlib

    root = Path(__file__).resolve().parents[1]
    suite = root / "validation" / "suite.py"
    if not (suite.is_file() and (root / "pyproject.toml").is_file()):
        raise CLIError(f"`refnlos {command}` needs a source checkout of refnlos (its validation/ "
                       "suite and scenes/flatland/ data are not part of the installed package); "
                       "clone the repository, run `pip install -e '.[validation]'` in it and run "
                       f"`refnlos {command}` there")
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    mod = importlib.import_module(f"validation.{name}")
    found = Path(sys.modules["validation"].__file__).resolve().parent
    if found != suite.parent:
        raise CLIError(f"`refnlos {command}`: the package 'validation' imported from {found} is "
                       f"not refnlos's suite in {suite.parent}; uninstall the other package "
                       "named 'validation'")
    return mod


def cmd_validate(args) -> int:
    suite = _checkout_module("suite", "validate")
    if args.compare:
        from .bench.cli import load_validation_baseline, validation_against

        base = load_validation_baseline(args.compare)   # a bad baseline fails before the suite
        rc = suite.main(full=args.full, output=args.output, cases=args.case)
        return max(rc, validation_against(base, Path(args.output) / "results.json"))
    return suite.main(full=args.full, output=args.output, cases=args.case)


def cmd_paper(args) -> int:
    paper = _checkout_module("paper", "paper")
    return paper.main(figures=args.figure, output=args.output, samples_scale=args.samples_scale)


def cmd_compare(args) -> int:
    from . import compare

    baseline = None
    if args.baseline:
        from .bench.cli import load_quality_baseline, quality_against

        baseline = load_quality_baseline(args.baseline)   # before any work
    if args.report_only:
        from .compare.report import write_report

        print(f"wrote {write_report(args.output)}")
        return quality_against(baseline, args.baseline, args.output) if args.baseline else 0
    if not args.study:
        raise CLIError("study: give a study file (or --report-only to rebuild a report)")
    study = compare.load_study(args.study)   # every error before any work
    try:
        r = compare.run_study(study, args.output, scheduler=args.scheduler,
                              workers=args.workers, resume=args.resume, cache_dir=args.cache,
                              progress=not args.no_progress,
                              command="refnlos " + " ".join(sys.argv[1:]),
                              cell_timeout_s=args.cell_timeout)
    except KeyboardInterrupt:
        print(f"refnlos compare: interrupted; the finished cells are kept in "
              f"{Path(args.output) / 'cells'}: continue with --resume", file=sys.stderr)
        return 130
    print(f"compare: {r['cells']} cells ({r['computed']} computed, {r['skipped']} resumed, "
          f"{r['errors']} failed) in {r['elapsed_s']:.1f} s; wrote {r['table']} and "
          f"{Path(args.output) / 'README.md'}")
    if args.baseline:
        return quality_against(baseline, args.baseline, args.output)
    return 0


def cmd_dataset(args) -> int:
    from .compare.dataset import load_dataset_spec, write_dataset

    spec = load_dataset_spec(args.spec)   # every error before any work
    try:
        r = write_dataset(spec, args.output, scheduler=args.scheduler, workers=args.workers,
                          cache_dir=args.cache, progress=not args.no_progress,
                          overwrite=args.overwrite)
    except KeyboardInterrupt:
        print(f"refnlos dataset: interrupted; the complete shards are kept in {args.output}: "
              "rerun the same command to continue", file=sys.stderr)
        return 130
    replaced = f"; replaced the old dataset ({r['removed']} shards)" if r["mode"] == \
        "overwrite" else ""
    print(f"dataset: {r['scenes']} scenes in {r['shards']} shard"
          f"{'' if r['shards'] == 1 else 's'}: {r['written']} written, "
          f"{r['skipped']} already complete{replaced}, in {r['elapsed_s']:.1f} s under "
          f"{args.output} (spec {r['spec_hash']})")
    return 0


COMMANDS = {"render": cmd_render, "reconstruct": cmd_reconstruct, "run": cmd_run,
            "noise": cmd_noise, "show": cmd_show, "info": cmd_info, "scenes": cmd_scenes,
            "live": cmd_live, "studio": cmd_studio, "validate": cmd_validate, "paper": cmd_paper,
            "compare": cmd_compare, "dataset": cmd_dataset, "cache": cmd_cache}


def cmd_bench(args) -> int:
    from .bench.cli import main as bench_main

    return bench_main(args)


COMMANDS["bench"] = cmd_bench


def cmd_import_flatland(args) -> int:
    from .io.flatland_cli import cmd_import_flatland as run

    return run(args)


def cmd_export_flatland(args) -> int:
    from .io.flatland_cli import cmd_export_flatland as run

    return run(args)


COMMANDS["import-flatland"] = cmd_import_flatland
COMMANDS["export-flatland"] = cmd_export_flatland


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from . import __version__

        print(f"refnlos {__version__}")
        return 0
    if not args.command:
        parser.print_help()
        return 2
    try:
        rc = _run_command(args)
    except BaseException as e:  # Ctrl-C while modules are still being imported
        if not _caused_by_interrupt(e):
            raise
        print(f"refnlos {args.command}: interrupted", file=sys.stderr)
        rc = 130
    render = sys.modules.get("refnlos.transport.render")
    if argv is None and render is not None and render.abandoned_launches():
        # An interrupted kernel launch still runs in a worker thread: the result is written,
        # so end now instead of waiting for the launch at interpreter exit.
        import os

        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(rc)
    return rc


def _caused_by_interrupt(exc: BaseException) -> bool:
    """``exc`` is a KeyboardInterrupt or was raised while handling one (an import that a
    Ctrl-C broke fails again with another error)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _one_line_warnings(command: str) -> None:
    """Warnings as one line each: ``refnlos COMMAND: warning: MESSAGE``."""
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message).replace("\n", " ")
        print(f"refnlos {command}: warning: {text}", file=sys.stderr)

    warnings.showwarning = show


def _run_command(args) -> int:
    """Run one command; every failure a user can cause or meet (bad values, files, folders,
    a full disk, missing memory, a closed pipe, signals) ends in one line on stderr and a
    documented exit status: 2 user error, 1 environment problem, 128 + signal when a render
    was stopped (its partial result kept), 141 for a closed output pipe."""

    from .checkpointing import RenderInterrupted, exit_status_for
    from .scene.errors import SceneError
    from .runtime.backend import BackendError

    known = [SceneError, BackendError, CLIError, FileNotFoundError]
    try:
        from .io.hdf5 import CaptureFileError

        known.append(CaptureFileError)
    except ImportError:
        pass
    import warnings

    name = f"refnlos {args.command}"
    saved = warnings.showwarning
    _one_line_warnings(args.command)
    try:
        threads = getattr(args, "threads", None)
        if threads is not None:
            # --threads holds for the whole command (render, set-up and imaging alike; a
            # render's threads= alone covers that render's launches only)
            from .runtime.backend import threads_for
            from .transport.render import check_threads

            check_threads(threads, "--threads", CLIError)

            with threads_for(threads):
                return COMMANDS[args.command](args)
        return COMMANDS[args.command](args)
    except BrokenPipeError:
        # `refnlos info x.h5 | head`: the reader went away; say nothing more.
        import os

        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141
    except tuple(known) as e:
        env = _environment_cause(e)
        if env is not None:     # a file error caused by the machine (full disk, read-only)
            print(f"{name}: error: {_os_error_line(env, getattr(e, 'path', None))}",
                  file=sys.stderr)
            return 1
        print(f"{name}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except ValueError as e:  # parameter validation errors name the parameter
        print(f"{name}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except MemoryError as e:
        print(f"{name}: error: out of memory{': ' + str(e) if str(e) else ''}",
              file=sys.stderr)
        return 1
    except RenderInterrupted as e:
        print(f"{name}: interrupted by {signal_name(e.signum)} before the first batch "
              "finished: nothing to keep", file=sys.stderr)
        return exit_status_for(e.signum)
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except OSError as e:  # the environment: read-only folder, full disk, a lock, ...
        print(f"{name}: error: {_os_error_line(e)}", file=sys.stderr)
        return 1
    finally:
        warnings.showwarning = saved


#: errno values that are the machine's state, not the user's input (exit status 1)
_ENVIRONMENT_ERRNOS = {28, 30, 13, 122, 5, 12, 24}   # ENOSPC EROFS EACCES EDQUOT EIO ENOMEM EMFILE


def _errno_of(e: OSError):
    """``e.errno``, or the ``errno = N`` that HDF5 writes into its message."""
    import re

    if e.errno is not None:
        return e.errno
    m = re.search(r"errno = (\d+)", str(e))
    return int(m.group(1)) if m else None


def _environment_cause(e: BaseException):
    """The OSError of the machine (full disk, read-only, ...) that caused ``e``, or None."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and _errno_of(e) in _ENVIRONMENT_ERRNOS:
            return e
        e = e.__cause__ or e.__context__
    return None


def _os_error_line(e: OSError, path=None) -> str:
    """One line for an OSError: what, where, and what to do."""
    import errno
    import os

    code = _errno_of(e)
    what = (os.strerror(code) if code in _ENVIRONMENT_ERRNOS else None) or e.strerror or str(e)
    where = e.filename or path
    where = f" ({where})" if where else ""
    hint = {errno.ENOSPC: "; free some space or write elsewhere",
            errno.EROFS: "; choose a writable folder",
            errno.EACCES: "; choose a writable folder",
            errno.EDQUOT: "; free some space or write elsewhere"}.get(code, "")
    return _one_line(f"{what}{where}{hint}")


def _one_line(e) -> str:
    """An error message on one line (HDF5's carry newlines)."""
    return " ".join(str(e).split())


def signal_name(signum: int) -> str:
    import signal

    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"

if __name__ == "__main__":
    raise SystemExit(main())

"""``refnlos import-flatland`` / ``export-flatland``: the command line of
:mod:`refnlos.io.flatland_files` (Flatland's download files). Only the standard library at
import, so that building the command line's parser stays cheap; the commands import the
readers and writers when they run.
"""
from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Any, Dict

from .flatland_constants import KAPPA_NOMINAL, KAPPA_RANGE, KINDS, SCALES



def _positive_float(text: str) -> float:
    import argparse

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number")
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number")
    return v


def _positive_int(text: str) -> int:
    import argparse

    try:
        v = int(float(text)) if "e" in text.lower() else int(text)
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer")
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return v


_SCALE_HELP = ("flatland (default): Flatland's numbers (import: the CSV's values bit for bit; "
               "export: kappa·N·w_s·H); refnlos: refnlos's absolute H (import: raw / "
               "(kappa·N·w_s); export: H as is). N: paths per laser spot; w_s: cos θ_s toward "
               "the sensor (Flatland's extra cosine)")


def add_cli_parsers(sub) -> None:
    """Add ``import-flatland`` and ``export-flatland`` to the command line's subparsers."""
    p = sub.add_parser(
        "import-flatland", help="read Flatland's downloads: Transient_signal.csv -> capture "
        "(.h5), Transient.csv -> image (.npz)",
        description="Turn Flatland's 'Download transient signal' (Transient_signal.csv, with "
                    "the Flatland JSON configuration it was captured with) into a tal HDF5 "
                    "capture, or its 'Download reconstruction data' (Transient.csv + "
                    "Transient.json) into an image file. The relation of Flatland's scale to "
                    "refnlos's H (H_flatland ≈ kappa·N·w_s·H, kappa ≈ 0.083-0.092) is "
                    "written into the output's metadata.")
    p.add_argument("input", help="Transient_signal.csv or Transient.csv")
    p.add_argument("-o", "--output", required=True,
                   help="a capture (.h5) for a transient signal; an image (.npz, .h5, .npy) "
                        "for reconstruction data")
    p.add_argument("--config", default=None, metavar="JSON",
                   help="the Flatland configuration (default: Transient<k>.json beside the "
                        "input, Flatland's numbering)")
    p.add_argument("--kind", choices=KINDS, default="auto",
                   help="what the input holds (default: from Flatland's file name, else from "
                        "the trailing commas of reconstruction data)")
    p.add_argument("--scale", choices=SCALES, default="flatland", help=_SCALE_HELP)
    p.add_argument("--kappa", type=_positive_float, default=KAPPA_NOMINAL,
                   help=f"kappa for --scale refnlos (default {KAPPA_NOMINAL}, the middle of "
                        f"the measured {KAPPA_RANGE[0]}-{KAPPA_RANGE[1]})")

    p = sub.add_parser(
        "export-flatland", help="write Flatland's download files from a capture and/or image",
        description="Write a refnlos capture (.h5) as Flatland's Transient_signal.csv and an "
                    "image (.npz/.h5/.npy) as its Transient.csv, with Transient.json (the "
                    "configuration) and refnlos_export.json (the scale and sensor-cosine "
                    "relation, what was written).")
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="a capture (.h5) and/or an image (.npz, .h5, .npy)")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--scale", choices=SCALES, default="flatland", help=_SCALE_HELP)
    p.add_argument("--kappa", type=_positive_float, default=KAPPA_NOMINAL,
                   help=f"kappa for --scale flatland (default {KAPPA_NOMINAL})")
    p.add_argument("--paths", type=_positive_int, default=None, metavar="N",
                   help="paths per laser spot N (default: the capture's samples)")
    p.add_argument("--bounces", type=int, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="bounce window (default: the capture's metadata)")
    p.add_argument("--config", default=None, metavar="CONFIG",
                   help="scene (.toml, Flatland .json or built-in) for Transient.json when the "
                        "inputs embed none")


def _output_lock(paths):
    """The writer locks of ``paths`` (:func:`refnlos.io._atomic.output_locks`)."""
    from ._atomic import output_locks

    return output_locks(paths)


def cmd_import_flatland(args) -> int:
    from .flatland_files import (RELATION, FlatlandFileError, _read_lines, detect_kind,
                                 find_config, read_reconstruction, read_transient_signal)
    from .paths import CAPTURE_SUFFIXES, check_output_file

    src = Path(args.input)
    if not src.is_file():
        raise FlatlandFileError(src, "no such file")
    lines = _read_lines(src)
    kind = args.kind if args.kind != "auto" else detect_kind(src, lines)
    config = args.config
    if config is None:
        found = find_config(src)
        if found is None:
            hint = ("Flatland's 'Download transient signal' writes no configuration: give the "
                    "JSON it was captured with" if kind == "signal" else
                    "'Download reconstruction data' writes Transient.json beside it")
            raise FlatlandFileError(src, "no configuration (.json) found beside it",
                                    fix=f"give it with --config ({hint})")
        config = found
        print(f"import-flatland: configuration {found} (found beside the input; --config "
              "chooses another)")
    if kind == "signal":
        out = check_output_file(args.output, suffixes=CAPTURE_SUFFIXES, what="a capture",
                                inputs=[src, config])
        with _output_lock([out]):
            from .hdf5 import write_capture

            cap = read_transient_signal(src, config, scale=args.scale, kappa=args.kappa)
            write_capture(out, cap)
        f = cap.metadata["flatland"]
        print(f"wrote {out}: H {cap.H.shape} ({cap.mode}, {cap.n_bins} bins of "
              f"{cap.delta_t_m:g} m, N = {f['paths_per_laser_spot_N']} paths per spot), "
              f"{'Flatland raw scale' if args.scale == 'flatland' else 'refnlos scale'}; "
              f"relation in metadata['flatland']: {RELATION}")
        return 0
    out = check_output_file(args.output, suffixes=(".npz", ".h5", ".hdf5", ".npy"),
                            what="an image", inputs=[src, config])
    with _output_lock([out]):
        from .images import save_image

        img = read_reconstruction(src, config)
        save_image(out, img)
    print(f"wrote {out}: {img.image.shape[1]}x{img.image.shape[0]} {img.camera} / "
          f"{img.filter} image ({'complex: magnitude + phase' if img.phase is not None else 'real'}"
          f") in Flatland's raw scale on Flatland's grid (params['grid'], params['relation'])")
    return 0


def _input_kind(path: Path) -> str:
    from .flatland_files import FlatlandFileError

    suf = path.suffix.lower()
    if suf in (".npz", ".npy"):
        return "image"
    if suf in (".h5", ".hdf5"):
        import h5py

        try:
            with h5py.File(path, "r") as f:
                if "H" in f:
                    return "capture"
                if "image" in f:
                    return "image"
        except OSError as e:
            raise FlatlandFileError(path, f"is not a readable HDF5 file ({e})") from None
        raise FlatlandFileError(path, "holds neither a capture (dataset H) nor an image "
                                "(dataset image)")
    raise FlatlandFileError(path, f"suffix {suf or '(none)'}: give a capture (.h5) or an "
                            "image (.npz, .h5, .npy)")


def cmd_export_flatland(args) -> int:
    from .flatland_files import (_SOURCE, RELATION, FlatlandFileError, config_for,
                                 write_reconstruction, write_transient_signal)
    from .paths import check_output_folder

    capture_path = image_path = None
    for inp in args.inputs:
        p = Path(inp)
        if not p.is_file():
            raise FlatlandFileError(p, "no such file")
        k = _input_kind(p)
        if k == "capture":
            if capture_path is not None:
                raise FlatlandFileError(p, "a second capture: export-flatland writes one "
                                        "Transient_signal.csv", fix="export them one by one")
            capture_path = p
        else:
            if image_path is not None:
                raise FlatlandFileError(p, "a second image: export-flatland writes one "
                                        "Transient.csv", fix="export them one by one")
            image_path = p
    out = check_output_folder(args.output, inputs=args.inputs)
    cap = img = scene = None
    if capture_path is not None:
        from .hdf5 import read_capture

        cap = read_capture(capture_path)
    if image_path is not None:
        from .images import load_image

        img = load_image(image_path)
    if args.config is not None:
        from ..scene import load_scene

        scene = load_scene(args.config)
    from .. import __version__

    sidecar: Dict[str, Any] = {"written_by": f"refnlos {__version__} export-flatland",
                               "inputs": [os.fspath(p) for p in args.inputs],
                               "relation": RELATION, "kappa_range": list(KAPPA_RANGE),
                               "kappa_source": _SOURCE}
    files = []
    if cap is not None:
        files.append(out / "Transient_signal.csv")
    if img is not None:
        files.append(out / "Transient.csv")
    json_path = out / "Transient.json"
    side_path = out / "refnlos_export.json"
    with _output_lock(files + [json_path, side_path]):
        try:
            config, notes = config_for(cap, img, paths=args.paths, bounces=args.bounces,
                                       scene=scene)
            if cap is not None:
                meta = write_transient_signal(out / "Transient_signal.csv", cap,
                                              scale=args.scale, kappa=args.kappa,
                                              paths=args.paths)
                sidecar["transient_signal"] = dict(meta, source=os.fspath(capture_path))
        except FlatlandFileError as e:
            raise e.with_path(capture_path or image_path) from None
        if img is not None:
            try:
                meta = write_reconstruction(out / "Transient.csv", img)
            except FlatlandFileError as e:
                raise e.with_path(image_path) from None
            sidecar["reconstruction"] = dict(meta, source=os.fspath(image_path),
                                             scale="the image's own values (refnlos's unit "
                                             "unless it came from Flatland)")
            if "grid_warning" in meta:
                notes.append(meta["grid_warning"])
        text = json.dumps(config, indent=4, ensure_ascii=False) + "\n"
        from ._atomic import atomic_path

        if "light_source" in config:
            with atomic_path(json_path) as tmp:
                Path(tmp).write_text(text, encoding="utf-8")
            files.append(json_path)
        else:
            notes.append("no Transient.json: an image alone does not say the capture's set-up "
                         "(give its capture too, or --config)")
        sidecar["notes"] = notes
        with atomic_path(side_path) as tmp:
            Path(tmp).write_text(json.dumps(sidecar, indent=2, ensure_ascii=False) + "\n",
                                 encoding="utf-8")
        files.append(side_path)
    for n in notes:
        warnings.warn(n, stacklevel=2)
    for f in files:
        print(f"wrote {f}")
    if cap is not None:
        print(f"export-flatland: Transient_signal.csv in "
              f"{'Flatland scale: kappa·N·w_s·H (kappa = ' + format(args.kappa, 'g') + ')' if args.scale == 'flatland' else 'refnlos scale: H as is'}"
              f"; the relation is in {side_path.name}")
    return 0


__all__ = ["add_cli_parsers", "cmd_import_flatland", "cmd_export_flatland"]

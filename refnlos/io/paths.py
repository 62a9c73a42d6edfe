"""Checks of output paths before any work starts.

:func:`check_output_file` refuses, with a one-line :class:`OutputPathError` naming the option,
an output that would be lost or would destroy something at the end of a long run: an existing
folder or a non-regular file (a device, a pipe), a suffix that does not match the format
written, one of the command's inputs (``reconstruct cap.h5 -o cap.h5``), or a folder where
nothing can be created (read-only, a file in the way). It creates missing parent folders (as
the writers would) and probes the folder by creating and removing a file, which also catches
read-only mounts that ``os.access`` misses when running as root.
"""
from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import Iterable, Optional, Sequence, Union

PathLike = Union[str, os.PathLike]

#: Suffixes per output format.
CAPTURE_SUFFIXES = (".h5", ".hdf5")
IMAGE_SUFFIXES = (".npy", ".npz", ".h5", ".hdf5", ".png")
PICTURE_SUFFIXES = (".png",)
FLUENCE_SUFFIXES = (".png", ".gif", ".mp4")


class OutputPathError(ValueError):
    """An output path cannot be used (one line naming the option, the path and the fix)."""


def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def _probe_folder(folder: Path, option: str, shown: str) -> None:
    probe = folder / f".refnlos-probe.{os.getpid()}.{secrets.token_hex(4)}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as e:
        raise OutputPathError(f"{option} {shown}: cannot create files in {folder} "
                              f"({e.strerror or e}); choose a writable folder") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


def ensure_folder(folder: PathLike, option: str = "-o", shown: Optional[str] = None) -> Path:
    """Create ``folder`` (and parents) if needed and check that files can be created in it."""
    d = Path(folder) if str(folder) else Path(".")
    shown = shown or os.fspath(folder)
    # the nearest existing ancestor must be a folder
    anc = d
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if anc.exists() and not anc.is_dir():
        raise OutputPathError(f"{option} {shown}: {anc} is a file, not a folder; choose "
                              "another output location")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputPathError(f"{option} {shown}: cannot create the folder {d} "
                              f"({e.strerror or e}); choose a writable location") from None
    _probe_folder(d, option, shown)
    return d


def check_output_file(path: PathLike, *, suffixes: Sequence[str], what: str,
                      inputs: Iterable[PathLike] = (), option: str = "-o") -> Path:
    """Check an output file name before any work; return it as a Path.

    Parameters
    ----------
    path : the output file.
    suffixes : allowed suffixes (lower case, with the dot), e.g. ``(".h5", ".hdf5")``.
    what : what is written (``"a capture"``), for the message.
    inputs : the command's input files; the output must be none of them.
    option : the option name shown in the message (``"-o"``, ``"--fluence"``).

    Raises
    ------
    OutputPathError
    """
    text = os.fspath(path)
    if not text.strip():
        raise OutputPathError(f"{option}: the output file name is empty")
    if text.endswith(("/", os.sep)):    # Path() would drop the slash and write the file
        stem = text.rstrip("/" + os.sep) or "out"
        example = stem if stem.lower().endswith(tuple(suffixes)) else stem + suffixes[0]
        raise OutputPathError(f"{option} {text}: ends with '/', which names a folder; give a "
                              f"file name (e.g. {example})")
    p = Path(text)
    if p.is_dir():
        raise OutputPathError(f"{option} {text}: is an existing folder; give a file name "
                              f"(e.g. {p / ('out' + suffixes[0])})")
    if p.exists() and not p.is_file():
        raise OutputPathError(f"{option} {text}: exists and is not a regular file (a device "
                              "or a pipe); choose a file name")
    if p.suffix.lower() not in suffixes:
        raise OutputPathError(f"{option} {text}: {what} is written as "
                              f"{' / '.join(suffixes)}, not {p.suffix or 'a file without a suffix'}"
                              f"; use e.g. {p.with_suffix(suffixes[0]).name}")
    for inp in inputs:
        if inp is None:
            continue
        if _same_file(p, Path(inp)):
            raise OutputPathError(f"{option} {text}: is an input of this command; writing it "
                                  "would destroy the input, choose another output name")
    ensure_folder(p.parent, option, text)
    return p


def check_output_folder(path: PathLike, *, inputs: Iterable[PathLike] = (),
                        option: str = "-o") -> Path:
    """Check (and create) an output folder before any work."""
    text = os.fspath(path)
    if not text.strip():
        raise OutputPathError(f"{option}: the output folder name is empty")
    p = Path(text)
    if p.exists() and not p.is_dir():
        raise OutputPathError(f"{option} {text}: is an existing file, not a folder; give a "
                              "folder name")
    for inp in inputs:
        if inp is not None and _same_file(p, Path(inp)):
            raise OutputPathError(f"{option} {text}: is an input of this command")
    return ensure_folder(p, option, text)


__all__ = ["OutputPathError", "check_output_file", "check_output_folder", "ensure_folder",
           "CAPTURE_SUFFIXES", "IMAGE_SUFFIXES", "PICTURE_SUFFIXES", "FLUENCE_SUFFIXES"]

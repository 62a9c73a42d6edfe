"""Atomic file replacement: write ``path + ".tmp"`` in the same folder, fsync, then ``os.replace``.

A reader never sees a half-written file under the target name: after a crash (exception, kill,
power loss) the target is either the complete new file or the previous one, untouched.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator, Union

PathLike = Union[str, os.PathLike]


def tmp_path_for(path: PathLike) -> Path:
    """The temporary name used while ``path`` is written (same folder: ``os.replace`` is
    atomic)."""
    p = Path(path)
    return p.with_name(p.name + ".tmp")


def _fsync(path: Path) -> None:
    try:
        with open(path, "rb+") as f:
            os.fsync(f.fileno())
    except OSError:  # some file systems refuse fsync; atomicity of os.replace still holds
        pass


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Context manager yielding a temporary path to write; on success it replaces ``path``.

    On any exception (including KeyboardInterrupt) the temporary file is removed and ``path`` is
    left as it was.

    >>> with atomic_path("out.h5") as tmp:        # doctest: +SKIP
    ...     write_everything_to(tmp)
    """
    target = Path(path)
    if target.is_dir():
        raise IsADirectoryError(f"{target}: is a folder, not a file name")
    tmp = tmp_path_for(target)
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise

"""Atomic file replacement and one-writer-per-output locks.

:func:`atomic_path` writes a temporary file *unique to the writer* in the target's folder
(``.NAME.PID.RANDOM.tmpSUFFIX``), fsyncs it, then ``os.replace``-s it over the target. A reader
never sees a half-written file under the target name: after a crash (exception, kill, power
loss) the target is either the complete new file or the previous one, untouched. Two processes
writing the same target never touch each other's temporary file; temporary files left by killed
processes (their PID no longer runs) are removed by the next writer.

:func:`output_lock` is an advisory ``flock`` on ``.NAME.lock`` next to the output, held for as
long as a command writes that output (a whole render with its checkpoints). A second process
asking for the same output gets :class:`OutputLockedError` at once (a clear refusal instead of
two writers replacing each other's file). The lock dies with its process (SIGKILL included), so
a stale lock file never blocks anybody.
"""
from __future__ import annotations

import contextlib
import errno
import os
import secrets
from pathlib import Path
from typing import Dict, Iterator, Tuple, Union

PathLike = Union[str, os.PathLike]

_TMP_TAG = ".tmp"


class OutputLockedError(OSError):
    """Another process is writing the same output file."""


def tmp_path_for(path: PathLike) -> Path:
    """A fresh temporary name for writing ``path`` (same folder, so ``os.replace`` is atomic;
    unique per process and call; the original suffix is kept last for tools that pick the
    format from it)."""
    p = Path(path)
    return p.with_name(f".{p.name}.{os.getpid()}.{secrets.token_hex(4)}{_TMP_TAG}{p.suffix}")


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by somebody else
        return True
    return True


def remove_stale_temporaries(path: PathLike) -> int:
    """Delete temporary files of ``path`` left by processes that no longer run; return how many."""
    p = Path(path)
    prefix = f".{p.name}."
    n = 0
    try:
        names = os.listdir(p.parent if str(p.parent) else ".")
    except OSError:
        return 0
    for name in names:
        if not (name.startswith(prefix) and _TMP_TAG in name[len(prefix):]):
            continue
        pid_text = name[len(prefix):].split(".", 1)[0]
        if not pid_text.isdigit() or _pid_alive(int(pid_text)):
            continue
        with contextlib.suppress(OSError):
            os.unlink(p.with_name(name))
            n += 1
    return n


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
    if target.exists() and not target.is_file():
        raise OSError(errno.EINVAL, f"{target}: exists and is not a regular file (a device or "
                                    "a pipe); choose a file name")
    remove_stale_temporaries(target)
    tmp = tmp_path_for(target)
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def lock_path_for(path: PathLike) -> Path:
    """The lock file of output ``path``."""
    p = Path(path)
    return p.with_name(f".{p.name}.lock")


#: Locks held by this process: resolved path -> (fd, depth). Re-entrant within one process.
_HELD: Dict[str, Tuple[int, int]] = {}


def _key(path: Path) -> str:
    return os.path.realpath(os.fspath(path))


@contextlib.contextmanager
def output_lock(path: PathLike) -> Iterator[Path]:
    """Hold the exclusive writer lock of output ``path`` (re-entrant within this process).

    Raises
    ------
    OutputLockedError
        at once (no waiting) when another process holds it; the message names the file and
        the PID of the other writer.
    """
    import fcntl

    target = Path(path)
    key = _key(target)
    if key in _HELD:
        fd, depth = _HELD[key]
        _HELD[key] = (fd, depth + 1)
        try:
            yield target
        finally:
            fd, depth = _HELD[key]
            _HELD[key] = (fd, depth - 1)
        return
    lock = lock_path_for(target)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = ""
            with contextlib.suppress(OSError, ValueError):
                other = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            os.close(fd)
            who = f" (pid {other})" if other.isdigit() else ""
            raise OutputLockedError(
                errno.EBUSY, f"{target}: another refnlos process{who} is writing this file; "
                             "wait for it to finish or choose another output name") from None
        except BaseException:
            os.close(fd)
            raise
        # The holder before us may have removed the lock file while we waited for it: lock
        # the file that is there now.
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except OSError:
        pass
    _HELD[key] = (fd, 1)
    try:
        yield target
    finally:
        fd, depth = _HELD[key]
        if depth > 1:  # pragma: no cover - unbalanced use
            _HELD[key] = (fd, depth - 1)
        else:
            del _HELD[key]
            with contextlib.suppress(OSError):
                os.unlink(lock)
            os.close(fd)


def output_locks(paths) -> "contextlib.ExitStack":
    """One ExitStack holding the writer lock (:func:`output_lock`) of every path in ``paths``;
    when one is held elsewhere, the locks taken so far are released and the error raised."""
    stack = contextlib.ExitStack()
    try:
        for p in paths:
            stack.enter_context(output_lock(p))
    except BaseException:
        stack.close()
        raise
    return stack

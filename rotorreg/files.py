"""File mechanics, in one place: atomic writes, same-file checks, readable-input checks.

Every writer of rotorreg (geometry, transform JSON and matrix, recordings, batch results) goes
through :func:`atomic_output`; every reader checks its input with :func:`check_readable`.
"""

from __future__ import annotations

import os
import secrets
import stat
from contextlib import contextmanager, suppress
from pathlib import Path

from .errors import FileError

__all__ = ["atomic_output", "check_readable", "read_bytes", "same_file", "one_line"]


def one_line(exc: BaseException, limit: int = 240) -> str:
    """A library exception as one short line: ``TypeName: message``."""
    text = " ".join(str(exc).split())
    text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_readable(path) -> Path:
    """Return ``path`` as a Path after checking that it is an existing, non-empty regular file."""
    p = Path(os.fspath(path))
    if not p.exists():
        raise FileError(p, "file not found")
    if p.is_dir():
        raise FileError(p, "is a directory, expected a file")
    if not p.is_file():
        raise FileError(p, "is not a regular file")
    if not os.access(p, os.R_OK):
        raise FileError(p, "permission denied: the file cannot be read")
    if p.stat().st_size == 0:
        raise FileError(p, "empty file (0 bytes)")
    return p


def read_bytes(p: Path) -> bytes:
    try:
        return p.read_bytes()
    except OSError as exc:
        raise FileError(p, f"cannot read: {one_line(exc)}") from exc


def same_file(a, b) -> bool:
    """True when ``a`` and ``b`` name one file (links followed); by resolved path if either is missing."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)




def _fsync_dir(folder: Path) -> None:
    """Flush a directory entry (POSIX); a no-op where directories cannot be opened."""
    with suppress(OSError, AttributeError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextmanager
def atomic_output(path):
    """Write a file atomically: yield a temporary path beside ``path``, then rename it over.

    The temporary file ``.<stem>.<random>.tmp<suffix>`` is created (empty) in the destination
    folder, so a writer that picks its format from the suffix still sees the right one. On
    normal exit it is fsync-ed and ``os.replace``-d onto ``path`` (taking over the existing
    file's permission bits); if the block raises, it is removed and an existing ``path`` is left
    untouched.

    Parameters
    ----------
    path : str or os.PathLike
        The file to create or replace.

    Yields
    ------
    pathlib.Path
        The temporary file to write.

    Raises
    ------
    FileError
        The destination is a directory, its folder does not exist, or the file cannot be
        created or renamed.
    """
    target = Path(os.fspath(path))
    folder = target.parent
    if target.is_dir():
        raise FileError(target, "is a directory, expected a file path to write")
    if not folder.is_dir():
        raise FileError(target, f"cannot write: the folder {str(folder)!r} does not exist")
    tmp = folder / f".{target.stem}.{secrets.token_hex(4)}.tmp{target.suffix}"
    try:
        # O_EXCL: never clobber anything; mode 0o666 lets the umask apply as for any new file
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        os.close(fd)
    except OSError as exc:
        raise FileError(target, f"cannot write: {one_line(exc)}") from exc
    try:
        if target.exists():
            with suppress(OSError):
                os.chmod(tmp, stat.S_IMODE(target.stat().st_mode))
        yield tmp
        try:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, target)
        except OSError as exc:
            raise FileError(target, f"cannot write: {one_line(exc)}") from exc
    except BaseException:
        with suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(folder)

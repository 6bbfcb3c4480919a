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

__all__ = ["OutputGroup", "atomic_output", "check_output", "check_readable", "read_bytes", "resolve_output",
           "own_descriptor", "same_file", "one_line", "STDOUT"]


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


def read_bytes(p: Path, limit: int | None = None, what: str = "file") -> bytes:
    """The bytes of a regular file; with ``limit``, refuse (FileError) a file larger than that, and
    never read more than ``limit + 1`` bytes even if the file grows meanwhile."""
    try:
        with open(p, "rb") as fh:
            if limit is None:
                return fh.read()
            size = os.fstat(fh.fileno()).st_size
            raw = fh.read(limit + 1) if size <= limit else b""
    except OSError as exc:
        raise FileError(p, f"cannot read: {one_line(exc)}") from exc
    if size > limit or len(raw) > limit:
        raise FileError(p, f"is {max(size, len(raw))} bytes, more than a {what} can be ({limit} bytes)")
    return raw


def read_records(p: Path, offset: int, count: int, record_size: int, buffer, truncated):
    """Read ``count`` fixed-size records from byte ``offset`` of ``p`` into ``buffer`` (a writable byte array of a
    whole number of records), a bufferful at a time: yields the number of records now at its start. A file that
    ends early raises FileError with ``truncated(records read)``."""
    per = len(buffer) // record_size
    view = memoryview(buffer)
    with open(p, "rb") as fh:
        fh.seek(offset)
        done = 0
        while done < count:
            k = min(per, count - done)
            got = fh.readinto(view[:k * record_size])
            if got != k * record_size:
                raise FileError(p, truncated(done + got // record_size))
            done += k
            yield k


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


#: The path that means standard output where an option documents it (``-o -``, ``--matrix-out -``).
STDOUT = "-"
_NAME_MAX = 255
_COPY_CHUNK = 1 << 20


def own_descriptor(path) -> int | None:
    """The file descriptor of this process that ``path`` names through links (``/dev/stdout``,
    ``/dev/fd/N``, ``/proc/self/fd/N``), or None. Such a path is written to that descriptor itself:
    its target may be a pipe (whose link text ``pipe:[N]`` is no path) or a file the shell opened,
    which a rename would take away from it."""
    import re

    own = rf"/(?:proc/(?:self|thread-self|{os.getpid()})/fd|dev/fd)/(\d+)"
    p = os.path.abspath(os.fspath(path))
    for _ in range(40):
        m = re.fullmatch(own, p)
        if m:
            return int(m.group(1))
        if not os.path.islink(p):
            return None
        try:
            p = os.path.normpath(os.path.join(os.path.dirname(p), os.readlink(p)))
        except OSError:
            return None
    return None


def resolve_output(path) -> Path:
    """Where writing ``path`` really goes: links followed to their final target (a dangling link to
    the file it names), so that a link is written through and never replaced. ``-`` stays ``-``; a
    path naming one of this process's descriptors (:func:`own_descriptor`) becomes ``/dev/fd/N``."""
    if os.fspath(path) == STDOUT:
        return Path(STDOUT)
    fd = own_descriptor(path)
    if fd is not None:
        return Path(f"/dev/fd/{fd}")
    try:
        return Path(os.path.realpath(os.fspath(path), strict=False))
    except OSError as exc:      # pragma: no cover - realpath is not strict; kept for odd file systems
        raise FileError(path, f"cannot resolve the path: {one_line(exc)}") from exc


def is_regular_destination(real: Path) -> bool:
    """True when writing ``real`` creates or replaces a regular file (False for ``-``, devices, FIFOs)."""
    if str(real) == STDOUT or own_descriptor(real) is not None:
        return False
    try:
        st = os.stat(real)
    except FileNotFoundError:
        return True
    except OSError as exc:      # a loop of symbolic links, a path through a file...
        raise FileError(real, f"cannot write: {one_line(exc)}") from exc
    return stat.S_ISREG(st.st_mode)


def check_output(path, what: str | None = None) -> None:
    """Raise :class:`FileError` now, before any work, if ``path`` cannot be written.

    ``what`` is how the message names the argument (e.g. ``"--output out.json"``); default the path.
    """
    label = what or os.fspath(path)
    real = resolve_output(path)
    if str(real) == STDOUT:
        return
    fd = own_descriptor(real)
    if fd is not None:
        try:
            import fcntl

            if fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_ACCMODE == os.O_RDONLY:
                raise FileError(label, f"names this process's file descriptor {fd}, which is not open for writing")
        except OSError:
            raise FileError(label, f"names this process's file descriptor {fd}, which is not open") from None
        return
    if len(real.name.encode()) > _NAME_MAX:
        raise FileError(label, f"the file name is longer than {_NAME_MAX} bytes")
    try:
        os.stat(real)
    except FileNotFoundError:
        pass
    except OSError as exc:      # ELOOP (a loop of links), ENOTDIR (a path through a file), ...
        raise FileError(label, f"cannot write: {exc.strerror or one_line(exc)}") from exc
    if real.is_dir():
        raise FileError(label, "is a directory, expected a file path")
    if not is_regular_destination(real):
        if not os.access(real, os.W_OK):
            raise FileError(label, "permission denied: cannot write to it")
        return
    folder = real.parent
    shown = f"{str(folder)!r}" + (f" (where the link {os.fspath(path)!r} points)" if os.path.islink(path) else "")
    if not folder.is_dir():
        raise FileError(label, f"cannot write: the folder {shown} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise FileError(label, f"cannot write: permission denied in the folder {shown}")


def _temp_name(real: Path) -> str:
    """A hidden temporary name beside ``real`` that keeps its suffix and fits in NAME_MAX."""
    tag = secrets.token_hex(4)
    name = f".{real.stem}.{tag}.tmp{real.suffix}"
    if len(name.encode()) > _NAME_MAX:
        name = f".rotorreg.{tag}.tmp{real.suffix}"[-_NAME_MAX:]
    return name


@contextmanager
def _signals_held():
    """SIGINT, SIGTERM and SIGHUP are delivered only after the block (main thread; elsewhere a no-op)."""
    import signal
    import threading

    held = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    mask = hasattr(signal, "pthread_sigmask") and threading.current_thread() is threading.main_thread()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held) if mask else None
    try:
        yield
    finally:
        if mask:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


class _Staged:
    """One output of an :class:`OutputGroup`: the user's path, where it really goes, and its temporary file."""

    __slots__ = ("path", "real", "tmp", "regular")

    def __init__(self, path, real: Path, tmp: Path, regular: bool):
        self.path, self.real, self.tmp, self.regular = path, real, tmp, regular


def _copy_to(tmp: Path, path, real: Path) -> None:
    """Stream the staged bytes into a non-regular destination (standard output, a device, a FIFO)."""
    try:
        own = 1 if str(real) == STDOUT else own_descriptor(real)
        if own is not None:
            import sys

            sys.stdout.flush()
            sys.stderr.flush()
            fd, close = own, False
        else:
            # O_NONBLOCK: a FIFO without a reader fails at once (ENXIO) instead of blocking forever
            fd = os.open(real, os.O_WRONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
            close = True
            os.set_blocking(fd, True)
        try:
            with open(tmp, "rb") as src:
                while chunk := src.read(_COPY_CHUNK):
                    view = memoryview(chunk)
                    while view:
                        view = view[os.write(fd, view):]
        finally:
            if close:
                os.close(fd)
    except OSError as exc:
        import errno

        why = "no process reads from it (a FIFO needs a reader)" if exc.errno == errno.ENXIO else one_line(exc)
        raise FileError(path, f"cannot write: {why}") from exc


class OutputGroup:
    """Write several files all or none: each is staged in a temporary file and only committed when
    every one has been written.

    ``stage(path)`` returns the temporary path to write. A link is written through to its target
    (the link stays); a regular destination gets its temporary beside it and is ``os.replace``-d
    (fsync-ed first, taking over the old file's permission bits), so each file is atomic; a
    non-regular destination — ``-`` (standard output), a character device, a FIFO — is never replaced:
    its bytes are staged in the system's temporary folder and then written to it directly, with write
    errors reported (``/dev/full`` is a :class:`FileError` naming the path). The commit writes those
    streams first, then renames the files in the order they were staged (stage the marker of a
    complete run, e.g. the JSON, last), with SIGINT, SIGTERM and SIGHUP held back until every rename
    is done. If anything fails before the commit, every temporary file is removed and no destination
    is touched.
    """

    def __init__(self):
        self._staged: list[_Staged] = []

    def stage(self, path) -> Path:
        check_output(path)
        real = resolve_output(path)
        regular = is_regular_destination(real)
        with _signals_held():       # a signal between creating the file and noting it would leak it
            if regular:
                tmp = real.parent / _temp_name(real)
                flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
                try:    # O_EXCL: never clobber anything; 0o666 lets the umask apply as for any new file
                    os.close(os.open(tmp, flags, 0o666))
                except OSError as exc:
                    raise FileError(path, f"cannot write: {one_line(exc)}") from exc
            else:
                import tempfile

                fd, name = tempfile.mkstemp(prefix=".rotorreg.", suffix=Path(os.fspath(path)).suffix)
                os.close(fd)
                tmp = Path(name)
            self._staged.append(_Staged(path, real, tmp, regular))
        if regular:
            with suppress(OSError):
                if real.exists():
                    os.chmod(tmp, stat.S_IMODE(real.stat().st_mode))
        return tmp

    def discard(self) -> None:
        with _signals_held():
            for s in self._staged:
                with suppress(OSError):
                    os.unlink(s.tmp)
            self._staged.clear()

    def commit(self) -> None:
        try:
            for s in self._staged:
                if not s.regular:
                    _copy_to(s.tmp, s.path, s.real)
            for s in self._staged:
                if s.regular:
                    try:
                        with open(s.tmp, "rb+") as fh:
                            os.fsync(fh.fileno())
                    except OSError as exc:
                        raise FileError(s.path, f"cannot write: {one_line(exc)}") from exc
            with _signals_held():
                for s in self._staged:
                    if s.regular:
                        try:
                            os.replace(s.tmp, s.real)
                        except OSError as exc:
                            raise FileError(s.path, f"cannot write: {one_line(exc)}") from exc
            for folder in {s.real.parent for s in self._staged if s.regular}:
                _fsync_dir(folder)
        finally:
            self.discard()

    def __enter__(self) -> "OutputGroup":
        return self

    def __exit__(self, kind, exc, tb) -> None:
        if kind is None:
            self.commit()
            return
        staged = list(self._staged)
        self.discard()
        # name the user's path, never our temporary one
        if isinstance(exc, FileError):
            for s in staged:
                if exc.path == str(s.tmp):
                    raise FileError(s.path, exc.message) from exc
        elif isinstance(exc, OSError):
            failed = next((s for s in staged if exc.filename in (str(s.tmp), s.tmp)), staged[-1] if staged else None)
            if failed is not None:
                raise FileError(failed.path, f"cannot write: {one_line(exc)}") from exc


@contextmanager
def atomic_output(path):
    """Write one file atomically: yield a temporary path to write, committed as in :class:`OutputGroup`.

    Raises
    ------
    FileError
        The destination is a directory, its folder does not exist or is not writable, or the write,
        the copy to a device or the rename failed; the message names ``path``.
    """
    group = OutputGroup()
    with group:
        yield group.stage(path)

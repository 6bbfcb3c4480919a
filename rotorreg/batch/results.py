"""The results file of a batch: one JSON line per pair, written by the parent process only.

Each record is one ``os.write`` of the complete line to a file opened with ``O_APPEND`` (fsync-ed
every few records, every second and at the end), so after a crash or ``kill -9`` every line is
complete or absent. Resuming drops a trailing partial line and skips the pairs whose id already has
a record (ok or error). Each id is written at most once per run, whatever an engine delivers twice.
"""

from __future__ import annotations

import errno
import json
import os
import time
from dataclasses import dataclass, field

from ..errors import FileError, UsageError
from ..files import _fsync_dir, same_file
from .manifest import INPUT_FIELDS, OUTPUT_FIELDS, one_line

__all__ = ["BatchSummary", "BatchInterrupted", "ResultsWriter", "Tally", "check_results_path",
           "check_batch_paths", "read_done"]

_SYNC_EVERY = 16            # fsync the results after this many records...
_SYNC_SECONDS = 1.0         # ...or this many seconds, whichever comes first


@dataclass
class BatchSummary:
    """What a batch run did.

    ``ok`` and ``skipped`` count the pairs aligned by this run and the pairs skipped by ``--resume``
    because they already had an ok record; ``failed`` counts every pair of the manifest whose record
    is an error, including error records kept from an earlier run (``failed_before`` of them), so
    ``ok + failed + skipped`` is the number of pairs and ``failed == 0`` means every pair succeeded.
    """

    ok: int
    failed: int
    skipped: int
    seconds: float
    results: str
    failed_before: int = 0
    failed_ids: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    @property
    def total(self) -> int:
        return self.ok + self.failed + self.skipped

    @property
    def text(self) -> str:
        line = (f"batch: {self.ok} ok, {self.failed} failed, {self.skipped} skipped in {self.seconds:.1f} s "
                f"(results in {self.results})")
        extra = []
        if self.failed_ids:
            shown = ", ".join(self.failed_ids[:5]) + (", ..." if len(self.failed_ids) > 5 else "")
            extra.append(f"failed ids: {shown} (see their error records)")
        extra += self.notes
        return line + ("\n  " + "; ".join(extra) if extra else "")


class BatchInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a batch; the records finished so far are in the results file (fsync-ed).

    ``recorded`` of the ``todo`` pairs of this run have a record; running again with ``resume=True``
    does the rest.
    """

    def __init__(self, recorded: int, todo: int, results: str):
        self.recorded, self.todo, self.results = recorded, todo, results
        super().__init__(f"batch interrupted: {recorded} of {todo} pairs recorded in {results}; run the same "
                         f"command with --resume to do the rest")


class Tally:
    """Writes each pair's record once (the first one delivered wins), counts, and reports progress.

    Parameters
    ----------
    writer : ResultsWriter
        Where the lines go.
    total : int
        Pairs this run has to record.
    progress : callable or None
        ``progress(done, total, failed)`` after each new record (and once at the start).
    recorder : BatchRecorder or None
        Given each new record and its prepared drawing (:meth:`rotorreg.batch.recording.BatchRecorder.add`);
        its ``drawing`` is what the engines ask the workers to prepare (None: nothing).
    """

    def __init__(self, writer, total, progress=None, recorder=None):
        self.writer, self.total, self.progress, self.recorder = writer, total, progress, recorder
        self.drawing = None if recorder is None else recorder.drawing
        self.ok = self.failed = 0
        self.failed_ids = []
        self.seen = set()
        if progress is not None:
            progress(0, total, 0)

    @property
    def done(self) -> int:
        return self.ok + self.failed

    def record(self, pair_id, status, line: bytes, payload=None) -> bool:
        """Write one pair's line unless that id was already written; True when written.

        ``payload`` (the pair's prepared drawing, or None) goes to the recorder only, never to the results.
        """
        if pair_id in self.seen:
            return False
        self.writer.write(line)
        self.seen.add(pair_id)
        if self.recorder is not None:
            self.recorder.add(pair_id, status, line, payload)
        if status == "ok":
            self.ok += 1
        else:
            self.failed += 1
            self.failed_ids.append(pair_id)
        if self.progress is not None:
            self.progress(self.done, self.total, self.failed)
        return True

    def record_error(self, pair, message, exit_code=1) -> bool:
        """Write an error record for ``pair`` (a manifest pair dict)."""
        return self.record(pair["id"], "error", error_line(pair, message, exit_code))


def error_record(pair, message, exit_code) -> dict:
    """The error record of a pair: ``id, status, error, exit_code, source, target``."""
    return {"id": pair["id"], "status": "error", "error": message, "exit_code": exit_code,
            "source": pair["source"], "target": pair["target"]}


def error_line(pair, message, exit_code=1) -> bytes:
    return (json.dumps(error_record(pair, message, exit_code), allow_nan=False) + "\n").encode("utf-8")


# --------------------------------------------------------------------------------------------
# the file


def check_results_path(results, manifest):
    """Refuse (``UsageError``) a results path that is a directory, in a missing folder, or the manifest."""
    if os.path.isdir(results):
        raise UsageError(f"--output {results}: is a directory, expected a file path")
    folder = os.path.dirname(os.path.abspath(results))
    if not os.path.isdir(folder):
        raise UsageError(f"--output {results}: the folder {os.path.dirname(results) or '.'!r} does not exist")
    if same_file(results, manifest):
        raise UsageError(f"--output {results}: is the manifest; rotorreg never writes over an input")


#: The longest line a results file of ours can have (a record is a few KiB).
MAX_RECORD_BYTES = 16 << 20


def _is_record(line: bytes) -> dict | None:
    try:
        rec = json.loads(line)
    except ValueError:
        return None
    if isinstance(rec, dict) and "id" in rec and rec.get("status") in ("ok", "error"):
        return rec
    return None


def _lock(fd, path) -> None:
    """Take an exclusive ``flock`` on ``fd`` or raise :class:`FileError`: another batch holds it."""
    try:
        import fcntl
    except ImportError:             # pragma: no cover - not POSIX
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise FileError(path, "another rotorreg batch is writing these results (the file is locked); "
                              "wait for it, or give this run its own results file") from None
    except OSError:                 # a file system without locks: run unlocked
        pass


def _identity(path):
    """``("real", realpath)`` and, for an existing file, ``("inode", dev, ino)``: what names one file."""
    keys = [("real", os.path.realpath(path))]
    try:
        st = os.stat(path)
        keys.append(("inode", st.st_dev, st.st_ino))
    except OSError:
        pass
    return keys


def check_batch_paths(pairs, manifest, results, recording=None):
    """Refuse (``UsageError``), before any pair runs, a batch whose outputs clash with its inputs or each other.

    One table of what names a file (links followed, hard links by inode): the inputs (the manifest and every
    input of every pair) first, then each output in turn — the results file, the batch recording, every
    output of every pair — refused when it names a file already in the table (an input, or an earlier output).
    """
    owners = {}

    def claim(path, label):
        keys = _identity(path)
        clash = next((owners[k] for k in keys if k in owners), None)
        for key in keys:
            owners.setdefault(key, label)
        return clash

    claim(manifest, "the manifest")
    for pair in pairs:
        for name in INPUT_FIELDS:
            if pair[name] is not None:
                claim(pair[name], f"the {name} input of pair {pair['id']!r} (manifest line {pair['line']})")
    clash = claim(results, "the results file")
    if clash is not None:
        raise UsageError(f"--output {results}: is {clash}; the results need a file of their own")
    if recording is not None:
        clash = claim(recording, "the batch recording")
        if clash is not None:
            raise UsageError(f"--rerun {recording}: is {clash}; give the recording its own file")
    for pair in pairs:
        for name in OUTPUT_FIELDS:
            if pair[name] is None:
                continue
            what = "output" if name == "output" else f"{name} output"
            label = f"the {what} of pair {pair['id']!r} (manifest line {pair['line']})"
            clash = claim(pair[name], label)
            if clash is not None:
                raise UsageError(f"{pair[name]}: {label} is {clash}; rotorreg never writes over an input or "
                                 f"twice to one file")


def read_done(results):
    """``({id: status}, dropped_partial_line)`` from an existing results file, to resume it.

    Only a results file of rotorreg is accepted: a regular file whose every complete line is a batch
    record (JSON with ``id`` and ``status``). A torn last line (an interrupted write) is trimmed only
    when at least one valid record precedes it; anything else is refused, and the file left as it is.
    """
    import stat

    try:
        fh = open(results, "rb+")
    except FileNotFoundError:
        return {}, False
    except OSError as exc:
        raise FileError(results, f"cannot open the results to resume: "
                                           f"{exc.strerror or one_line(exc)}") from exc
    with fh:
        if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
            raise FileError(results, "is not a regular file; --resume needs the results file of an earlier run")
        _lock(fh.fileno(), results)     # never trim a line that another run is still writing
        done = {}
        complete = 0            # bytes up to the end of the last complete line
        dropped = False
        number = 0
        while line := fh.readline(MAX_RECORD_BYTES + 1):
            number += 1
            if not line.endswith(b"\n"):
                if len(line) > MAX_RECORD_BYTES:
                    raise FileError(results, f"line {number}: longer than {MAX_RECORD_BYTES} bytes, not a rotorreg "
                                             f"batch record; run without --resume (and --force) to replace the file")
                if not done:
                    raise FileError(results, "not a results file of rotorreg (no complete batch record before "
                                             "its last line); refusing to resume it")
                dropped = True  # the trailing partial line of an interrupted write
                break
            complete += len(line)
            if not line.strip():
                continue
            rec = _is_record(line)
            if rec is None:
                raise FileError(results, f"line {number}: not a rotorreg batch record (JSON with id and "
                                         f"status); run without --resume (and --force) to replace the file")
            done[str(rec["id"])] = rec["status"]
        if dropped:
            fh.truncate(complete)
            fh.flush()
            os.fsync(fh.fileno())
    return done, dropped


class ResultsWriter:
    """Appends complete lines with one ``os.write`` each; fsync every few records, every second and on close.

    Parameters
    ----------
    path : str
        The results file.
    truncate : bool
        Start an empty file (a new run) rather than append (resume).
    """

    def __init__(self, path, truncate):
        self.path = path
        self.fd = None
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | getattr(os, "O_CLOEXEC", 0)
        try:
            self.fd = os.open(path, flags, 0o666)
        except OSError as exc:
            raise FileError(path, f"cannot write the results: "
                                            f"{exc.strerror or one_line(exc)}") from exc
        self.lock()
        if truncate:
            os.ftruncate(self.fd, 0)
        _fsync_dir(os.path.dirname(os.path.abspath(path)))   # the new file's name survives a power cut too
        self.written = 0
        self._syncable = True
        self._pending = 0
        self._last_sync = time.monotonic()

    def lock(self) -> None:
        """An exclusive lock for the run (released on close and when the process dies): a second batch on
        the same results file is refused instead of interleaving or truncating the first one's records."""
        try:
            _lock(self.fd, self.path)
        except FileError:
            os.close(self.fd)
            self.fd = None
            raise

    def write(self, line: bytes) -> None:
        try:
            n = os.write(self.fd, line)
            while n < len(line):            # only on a short write (disk nearly full): finish the line
                line = line[n:]
                n = os.write(self.fd, line)
        except OSError as exc:
            raise FileError(self.path, f"cannot write the results: "
                                                 f"{exc.strerror or one_line(exc)}") from exc
        self.written += 1
        self._pending += 1
        if self._pending >= _SYNC_EVERY or time.monotonic() - self._last_sync >= _SYNC_SECONDS:
            self.sync()

    def sync(self) -> None:
        if self._pending and self._syncable:
            try:
                os.fsync(self.fd)
            except OSError as exc:
                if exc.errno in (errno.EINVAL, errno.ENOTSUP, errno.EROFS):   # a pipe or device: nothing to sync
                    self._syncable = False
                    return
                raise FileError(self.path, f"cannot write the results: "
                                                     f"{exc.strerror or one_line(exc)}") from exc
        self._pending = 0
        self._last_sync = time.monotonic()

    def close(self) -> None:
        if self.fd is None:
            return
        try:
            self.sync()
        finally:
            os.close(self.fd)
            self.fd = None



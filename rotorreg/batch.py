"""Batch alignment: align every pair of a manifest, one JSON Lines record per pair, nothing lost.

Manifest
    CSV with a header (columns in any order; ``,``, tab or ``;`` separated, chosen from the header
    line) or JSON Lines (``.jsonl``/``.ndjson``, or any file whose first non-blank character is
    ``{``). Columns/keys: ``source``, ``target`` (required); ``id``, ``correspondences``, ``weights``,
    ``output``, ``matrix_out``, ``aligned``, ``rerun``, ``inliers_out`` (optional; an empty CSV cell or
    a JSON ``null``/``""`` means absent). A pair without an id gets its 1-based line number in the
    manifest (CSV: the header is line 1) as id; ids must be unique. Relative paths are relative to
    the manifest's folder. Any problem with the manifest itself is an error naming the manifest and
    the line (exit 1) before any pair runs; a missing or bad *pair* file is that pair's error record.

Results
    One JSON object per line: the ``rotorreg align --json`` object plus ``id``, ``status: "ok"`` and
    ``warnings``; or ``{"id", "status": "error", "error", "exit_code", "source", "target"}``. The
    parent process is the only writer: each record is one ``os.write`` of the complete line to a file
    opened with ``O_APPEND`` (fsync-ed every few records and at the end), so after a crash or
    ``kill -9`` every line is complete or absent. ``--resume`` drops a trailing partial line and
    skips the pairs whose id already has a record (ok or error).

Workers
    ``jobs == 1`` runs in this process. Otherwise a ``ProcessPoolExecutor`` whose workers each get
    one BLAS thread (``OPENBLAS_NUM_THREADS=1`` etc. unless set). Start method: ``fork`` on Linux
    when this process is still single-threaded and has not imported numpy, which is the case for the
    ``rotorreg batch`` command (the parent only parses, dispatches and writes; it never loads numpy);
    otherwise ``forkserver``, started early and pre-importing :mod:`rotorreg.pipeline`, so workers
    are forked from a clean single-threaded server rather than from a process whose BLAS thread pool
    is running; ``spawn`` where neither exists. ``ROTORREG_BATCH_START_METHOD`` forces one (tests,
    benchmarks). Pairs are sent in chunks sized on the fly from the measured time per pair (about
    50 ms of work per chunk, 1 pair until measured), two chunks in flight per worker. A worker that
    dies (segfault, OOM kill) loses only the chunks in flight: their pairs are rerun one at a time in
    a new pool, and a pair that kills a worker on its own gets an error record. Workers ignore
    SIGINT (Ctrl-C is the parent's: it stops dispatching, records the pairs in progress, re-raises)
    and exit by themselves within a second when the parent dies (``kill -9``).
"""

from __future__ import annotations

import csv
import errno
import io
import json
import math
import os
import sys
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field

from .files import same_file

__all__ = ["BatchSummary", "read_manifest", "run_batch", "FIELDS", "REQUIRED_FIELDS"]

INPUT_FIELDS = ("source", "target", "correspondences", "weights")
OUTPUT_FIELDS = ("output", "matrix_out", "aligned", "rerun", "inliers_out")
PATH_FIELDS = INPUT_FIELDS + OUTPUT_FIELDS
#: Every column/key a manifest may have.
FIELDS = ("id",) + PATH_FIELDS
REQUIRED_FIELDS = ("source", "target")

#: multiprocessing start method of the worker pool: "auto" (see :func:`_start_method`), or a fixed one.
START_METHOD = os.environ.get("ROTORREG_BATCH_START_METHOD", "auto")
#: Environment variables set to 1 (unless already set) for worker processes: one BLAS thread each.
_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
_CHUNK_SECONDS = 0.05       # aim for this much work per task sent to a worker
_MAX_CHUNK = 32
_SYNC_EVERY = 16            # fsync the results after this many records...
_SYNC_SECONDS = 1.0         # ...or this many seconds, whichever comes first


def _errors():
    """:mod:`rotorreg.errors`, imported on first use: importing rotorreg loads numpy (~0.1 s and a BLAS
    thread pool), which the dispatching process of a pool never needs."""
    from rotorreg import errors

    return errors


def _one_line(text) -> str:
    return " ".join(str(text).split())


# --------------------------------------------------------------------------------------------
# summary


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


# --------------------------------------------------------------------------------------------
# the manifest


def _manifest_error(path, line, message):
    return _errors().FileError(path, f"line {line}: {message}" if line else message)


def _unknown_message(names) -> str:
    import difflib

    parts = []
    for name in names:
        close = difflib.get_close_matches(name, FIELDS, n=1, cutoff=0.6)
        parts.append(repr(name) + (f" (did you mean {close[0]!r}?)" if close else ""))
    return (f"unknown column{'s' if len(names) > 1 else ''} {', '.join(parts)}; "
            f"the columns are {', '.join(FIELDS)} (source and target required)")


def _check_columns(path, line, names, what="column"):
    unknown = [n for n in names if n not in FIELDS]
    if unknown:
        raise _manifest_error(path, line, _unknown_message(unknown))
    missing = [n for n in REQUIRED_FIELDS if n not in names]
    if missing:
        raise _manifest_error(path, line, f"missing required {what}{'s' if len(missing) > 1 else ''} "
                                          f"{', '.join(map(repr, missing))}")


def _csv_rows(path, text):
    """(line, {column: str or None}) per data row of a CSV manifest with a header."""
    first = next((ln for ln in text.splitlines() if ln.strip()), "")
    delimiter = "," if "," in first else "\t" if "\t" in first else ";" if ";" in first else ","
    reader = csv.reader(io.StringIO(text, newline=""), delimiter=delimiter, strict=True)
    header = None
    header_line = 0
    rows = []
    line = 1
    while True:
        try:
            row = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            raise _manifest_error(path, line, f"not valid CSV ({_one_line(exc)})") from exc
        start, line = line, reader.line_num + 1
        if not any(cell.strip() for cell in row):
            continue
        if header is None:
            header = [cell.strip().lower() for cell in row]
            header_line = start
            for i, name in enumerate(header):
                if not name:
                    raise _manifest_error(path, start, f"column {i + 1} of the header has no name")
                if header.index(name) != i:
                    raise _manifest_error(path, start, f"column {name!r} appears twice in the header")
            _check_columns(path, start, header)
            continue
        if len(row) != len(header):
            raise _manifest_error(path, start, f"{len(row)} value{'' if len(row) == 1 else 's'}, but the header "
                                               f"(line {header_line}) has {len(header)} columns")
        rows.append((start, {name: (cell.strip() or None) for name, cell in zip(header, row)}))
    if header is None:
        raise _errors().FileError(path, "empty manifest: expected a CSV header (source,target,...) and one row "
                                        "per pair, or JSON Lines")
    return rows


def _jsonl_rows(path, text):
    """(line, {key: str or None}) per object of a JSON Lines manifest."""
    rows = []
    for number, raw in enumerate(text.split("\n"), 1):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise _manifest_error(path, number, f"not valid JSON ({exc.msg} at column {exc.colno})") from exc
        if not isinstance(obj, dict):
            raise _manifest_error(path, number, f"expected a JSON object {{\"source\": ..., \"target\": ...}}, "
                                                f"got {type(obj).__name__}")
        _check_columns(path, number, list(obj), what="key")
        rec = {}
        for key, value in obj.items():
            if value is None or value == "":
                rec[key] = None
            elif key == "id" and isinstance(value, int) and not isinstance(value, bool):
                rec[key] = str(value)
            elif isinstance(value, str):
                rec[key] = value.strip() or None
            else:
                raise _manifest_error(path, number, f"{key!r} must be a string"
                                                    f"{' or an integer' if key == 'id' else ''}, got {value!r}")
        rows.append((number, rec))
    return rows


def _is_jsonl(path, text) -> bool:
    suffix = os.path.splitext(path)[1].lower()
    if suffix in (".jsonl", ".ndjson"):
        return True
    if suffix in (".csv", ".tsv"):
        return False
    return text.lstrip()[:1] == "{"


def read_manifest(manifest) -> list[dict]:
    """The pairs of a manifest: dicts with ``id``, ``line`` and every field of :data:`FIELDS`
    (paths resolved against the manifest's folder, absent ones ``None``).

    Raises :class:`~rotorreg.errors.FileError` naming the manifest and the 1-based line.
    """
    path = os.fspath(manifest)
    if not os.path.exists(path):
        raise _errors().FileError(path, "cannot read the manifest: no such file")
    if os.path.isdir(path):
        raise _errors().FileError(path, "is a directory, expected a manifest file (CSV with a header, or JSON Lines)")
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise _errors().FileError(path, f"cannot read the manifest: {exc.strerror or _one_line(exc)}") from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise _manifest_error(path, line, f"not UTF-8 text ({exc.reason}); a manifest is CSV or JSON Lines") from exc
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        raise _manifest_error(path, line, "contains a NUL byte; a manifest is CSV or JSON Lines text")
    rows = _jsonl_rows(path, text) if _is_jsonl(path, text) else _csv_rows(path, text)
    if not rows:
        raise _errors().FileError(path, "empty manifest: no pairs listed")

    base = os.path.dirname(path)
    pairs, ids, outputs = [], {}, {}
    for line, rec in rows:
        for name in REQUIRED_FIELDS:
            if not rec.get(name):
                raise _manifest_error(path, line, f"empty {name!r}: every pair needs a source and a target")
        pair_id = rec.get("id") or str(line)
        if pair_id in ids:
            hint = "" if rec.get("id") and pairs[ids[pair_id]]["explicit_id"] else \
                " (a pair without an id gets its line number as id)"
            raise _manifest_error(path, line, f"duplicate id {pair_id!r}, also the id of the pair on line "
                                              f"{pairs[ids[pair_id]]['line']}{hint}; ids must be unique")
        pair = {"id": pair_id, "line": line, "explicit_id": bool(rec.get("id"))}
        for name in PATH_FIELDS:
            value = rec.get(name)
            pair[name] = None if value is None else os.path.join(base, os.path.expanduser(value))
        for name in OUTPUT_FIELDS:
            if pair[name] is not None:
                real = os.path.realpath(pair[name])
                if real in outputs:
                    other_line, other_name = outputs[real]
                    raise _manifest_error(path, line, f"{name} {rec[name]} is also the {other_name} of the pair on "
                                                      f"line {other_line}; give each output its own file")
                outputs[real] = (line, name)
        ids[pair_id] = len(pairs)
        pairs.append(pair)
    return pairs


# --------------------------------------------------------------------------------------------
# the results file


def _check_results_path(results, manifest):
    if os.path.isdir(results):
        raise _errors().UsageError(f"--output {results}: is a directory, expected a file path")
    folder = os.path.dirname(os.path.abspath(results))
    if not os.path.isdir(folder):
        raise _errors().UsageError(f"--output {results}: the folder {os.path.dirname(results) or '.'!r} does not exist")
    if same_file(results, manifest):
        raise _errors().UsageError(f"--output {results}: is the manifest; rotorreg never writes over an input")


def _check_results_against_pairs(results, pairs):
    real = os.path.realpath(results)
    try:
        st = os.stat(results)
    except OSError:
        st = None
    hardlinked = st is not None and st.st_nlink > 1
    for pair in pairs:
        for name in PATH_FIELDS:
            p = pair[name]
            if p is None:
                continue
            same = os.path.realpath(p) == real
            if not same and hardlinked:
                try:
                    ps = os.stat(p)
                    same = (ps.st_dev, ps.st_ino) == (st.st_dev, st.st_ino)
                except OSError:
                    pass
            if same:
                kind = "input" if name in INPUT_FIELDS else "output"
                raise _errors().UsageError(f"--output {results}: is the {name} {kind} of pair {pair['id']!r} "
                                 f"(manifest line {pair['line']}); the results need a file of their own")


def _read_done(results):
    """``({id: status}, dropped_partial_line)`` from an existing results file; truncates a partial last line."""
    try:
        fh = open(results, "rb+")
    except FileNotFoundError:
        return {}, False
    except OSError as exc:
        raise _errors().FileError(results, f"cannot open the results to resume: "
                                           f"{exc.strerror or _one_line(exc)}") from exc
    with fh:
        done = {}
        complete = 0            # bytes up to the end of the last complete line
        dropped = False
        for number, line in enumerate(fh, 1):
            if not line.endswith(b"\n"):
                dropped = True  # the trailing partial line of an interrupted write
                break
            complete += len(line)
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except ValueError:
                rec = None
            if not isinstance(rec, dict) or "id" not in rec or rec.get("status") not in ("ok", "error"):
                raise _errors().FileError(results, f"line {number}: not a rotorreg batch record (JSON with id and "
                                                   f"status); run without --resume to replace the file")
            done[str(rec["id"])] = rec["status"]
        if dropped:
            fh.truncate(complete)
            fh.flush()
            os.fsync(fh.fileno())
    return done, dropped


def _fsync_dir(folder) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class _ResultsWriter:
    """Appends complete lines with one ``os.write`` each; fsync every few records and on close."""

    def __init__(self, path, truncate):
        self.path = path
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | getattr(os, "O_CLOEXEC", 0)
        if truncate:
            flags |= os.O_TRUNC
        try:
            self.fd = os.open(path, flags, 0o666)
        except OSError as exc:
            raise _errors().FileError(path, f"cannot write the results: "
                                            f"{exc.strerror or _one_line(exc)}") from exc
        _fsync_dir(os.path.dirname(os.path.abspath(path)))   # the new file's name survives a power cut too
        self.written = 0
        self._syncable = True
        self._pending = 0
        self._last_sync = time.monotonic()

    def write(self, line: bytes) -> None:
        try:
            n = os.write(self.fd, line)
            while n < len(line):            # only on a short write (disk nearly full): finish the line
                line = line[n:]
                n = os.write(self.fd, line)
        except OSError as exc:
            raise _errors().FileError(self.path, f"cannot write the results: "
                                                 f"{exc.strerror or _one_line(exc)}") from exc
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
                raise _errors().FileError(self.path, f"cannot write the results: "
                                                     f"{exc.strerror or _one_line(exc)}") from exc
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


# --------------------------------------------------------------------------------------------
# one pair (runs in a worker, or in this process with jobs == 1)


def _error_record(pair, message, exit_code):
    return {"id": pair["id"], "status": "error", "error": message, "exit_code": exit_code,
            "source": pair["source"], "target": pair["target"]}


def _align_pair(pair, options):
    """``(status, complete JSON line as bytes)`` for one pair; never raises an ``Exception``."""
    from rotorreg.errors import RotorregError

    try:
        from .pipeline import align_files

        report = align_files(
            pair["source"], pair["target"],
            output=pair["output"], matrix_out=pair["matrix_out"], aligned=pair["aligned"],
            rerun=pair["rerun"], inliers_out=pair["inliers_out"],
            correspondences=pair["correspondences"], weights=pair["weights"],
            **options,
        )
        rec = {"id": pair["id"], "status": "ok"}
        rec.update(report.data)
        rec["id"], rec["status"] = pair["id"], "ok"
        rec["warnings"] = [_one_line(w) for w in report.warnings]
        line = json.dumps(rec)
    except RotorregError as exc:
        code = getattr(exc, "exit_code", 1)
        rec = _error_record(pair, _one_line(exc), code if code in (1, 2, 3) else 1)
        line = json.dumps(rec)
    except Exception as exc:  # noqa: BLE001 - one bad pair never stops the others
        rec = _error_record(pair, f"internal error: {type(exc).__name__}: {_one_line(exc)}", 1)
        line = json.dumps(rec)
    return rec["status"], (line + "\n").encode("utf-8")


def _align_chunk(chunk, options):
    """Worker task: ``(seconds, [(id, status, line), ...])``."""
    t0 = time.perf_counter()
    out = [(pair["id"],) + _align_pair(pair, options) for pair in chunk]
    return time.perf_counter() - t0, out


def _watch_parent(parent_pid, ppid):
    while True:
        time.sleep(0.5)
        gone = os.getppid() != ppid
        if not gone:
            try:
                os.kill(parent_pid, 0)
            except ProcessLookupError:
                gone = True
            except OSError:
                pass
        if gone:                     # the batch process was killed: don't linger as an orphan
            os._exit(1)


def _worker_init(parent_pid):
    import signal
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to handle
    threading.Thread(target=_watch_parent, args=(parent_pid, os.getppid()), daemon=True).start()


# --------------------------------------------------------------------------------------------
# running


class _Progress:
    """``\\r[#####     ] 123/1000`` on stderr, at most ~10 updates a second; silent when disabled."""

    def __init__(self, total, enabled, stream=None):
        self.total, self.enabled = total, enabled and total > 0
        self.stream = stream or sys.stderr
        self.t0 = self.last = time.monotonic()
        self.drawn = False

    def update(self, done, failed, force=False):
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self.last < 0.1:
            return
        self.last = now
        width = 30
        filled = int(width * done / self.total) if self.total else width
        rate = done / (now - self.t0) if now > self.t0 else 0.0
        text = f"\r[{'#' * filled}{' ' * (width - filled)}] {done}/{self.total}"
        if failed:
            text += f", {failed} failed"
        text += f"  {rate:.1f} pairs/s "
        try:
            self.stream.write(text)
            self.stream.flush()
            self.drawn = True
        except (OSError, ValueError):
            self.enabled = False

    def close(self):
        if self.drawn:
            try:
                self.stream.write("\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass
            self.drawn = False


class _Tally:
    def __init__(self, writer, bar):
        self.writer, self.bar = writer, bar
        self.ok = self.failed = 0
        self.failed_ids = []

    def record(self, pair_id, status, line):
        self.writer.write(line)
        if status == "ok":
            self.ok += 1
        else:
            self.failed += 1
            self.failed_ids.append(pair_id)
        self.bar.update(self.ok + self.failed, self.failed)


def _default_jobs() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@contextmanager
def _single_threaded_blas():
    """Set the BLAS/OpenMP thread variables to 1 (unless the user set them) for the workers started inside."""
    added = [v for v in _THREAD_VARS if v not in os.environ]
    for v in added:
        os.environ[v] = "1"
    try:
        yield
    finally:
        for v in added:
            os.environ.pop(v, None)


def _start_method() -> str:
    """``fork`` on Linux while this process is still single-threaded and has not loaded numpy (the
    ``rotorreg batch`` command: only click is loaded here, no BLAS thread pool), otherwise
    ``forkserver`` (a clean single-threaded server forks the workers), else ``spawn``."""
    import multiprocessing
    import threading

    if START_METHOD != "auto":
        return START_METHOD
    methods = multiprocessing.get_all_start_methods()
    if ("fork" in methods and sys.platform.startswith("linux") and threading.active_count() == 1
            and not any(m in sys.modules for m in ("numpy", "rotorreg.registration", "trimesh", "open3d", "rerun"))):
        return "fork"
    return "forkserver" if "forkserver" in methods else "spawn"


def _mp_context(method=None):
    import multiprocessing

    try:
        ctx = multiprocessing.get_context(method or _start_method())
    except ValueError:
        ctx = multiprocessing.get_context("spawn")
    if ctx.get_start_method() == "forkserver":
        ctx.set_forkserver_preload(["rotorreg.pipeline"])
    return ctx


def _start_server_early(method):
    """Start the fork server now, so that its imports (~0.2 s) overlap with reading the manifest and the
    results; the workers are forked from it later. Best effort: otherwise it starts with the first worker."""
    try:
        ctx = _mp_context(method)
        if ctx.get_start_method() == "forkserver":
            from multiprocessing import forkserver

            with _single_threaded_blas():
                forkserver.ensure_running()
    except Exception:  # noqa: BLE001 - the pool will start it (or report why it cannot)
        pass


def _kill_workers(executor):
    for proc in list((getattr(executor, "_processes", None) or {}).values()):
        try:
            proc.kill()
        except Exception:  # noqa: BLE001 - already gone
            pass


def _run_in_process(todo, options, tally):
    for pair in todo:
        status, line = _align_pair(pair, options)
        tally.record(pair["id"], status, line)


def _ping():
    return os.getpid()


def _check_workers_start(executor):
    """Fail clearly (instead of recording every pair as a crash) when worker processes cannot start at all."""
    from concurrent.futures.process import BrokenProcessPool

    with _single_threaded_blas():
        fut = executor.submit(_ping)
    try:
        fut.result()
    except BrokenProcessPool as exc:
        raise _errors().RotorregError("cannot start worker processes for -j/--jobs > 1 (a worker exited while "
                                      "starting; see the messages above); run with -j 1 to align in this process"
                                      ) from exc


def _run_pool(todo, options, jobs, tally, method):
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = deque(todo)
    suspects = deque()        # pairs of chunks lost with a dead worker: rerun one at a time
    per_pair = None           # measured seconds per pair (moving average)
    window = 2 * jobs
    ctx = _mp_context(method)

    def next_chunk():
        if per_pair is None:
            size = 1
        else:
            size = int(_CHUNK_SECONDS / max(per_pair, 1e-6))
        size = max(1, min(size, _MAX_CHUNK, math.ceil(len(queue) / window)))
        return [queue.popleft() for _ in range(min(size, len(queue)))]

    while queue or suspects:
        with _single_threaded_blas():
            executor = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init,
                                           initargs=(os.getpid(),))
        inflight = {}
        broken = False
        try:
            _check_workers_start(executor)
            while True:
                while len(inflight) < window and not broken:
                    alone = bool(suspects)
                    if alone:
                        if inflight:
                            break
                        chunk = [suspects.popleft()]
                    elif queue:
                        chunk = next_chunk()
                    else:
                        break
                    with _single_threaded_blas():     # workers start lazily, on submit
                        fut = executor.submit(_align_chunk, chunk, options)
                    inflight[fut] = (chunk, alone)
                if not inflight:
                    break
                done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for fut in done:
                    chunk, alone = inflight.pop(fut)
                    try:
                        seconds, out = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        if alone:
                            pair = chunk[0]
                            rec = _error_record(pair, "internal error: the worker process died while aligning "
                                                      "this pair (crash or out of memory)", 1)
                            tally.record(pair["id"], "error", (json.dumps(rec) + "\n").encode("utf-8"))
                        else:
                            suspects.extend(chunk)
                        continue
                    except Exception as exc:  # noqa: BLE001 - e.g. a pickling problem: fail the chunk, go on
                        for pair in chunk:
                            rec = _error_record(pair, f"internal error: {type(exc).__name__}: {_one_line(exc)}", 1)
                            tally.record(pair["id"], "error", (json.dumps(rec) + "\n").encode("utf-8"))
                        continue
                    for pair_id, status, line in out:
                        tally.record(pair_id, status, line)
                    t = seconds / max(1, len(out))
                    per_pair = t if per_pair is None else 0.7 * per_pair + 0.3 * t
                if broken and not inflight:
                    break
        except KeyboardInterrupt:
            # stop: cancel what has not started, record what finishes; a second Ctrl-C stops at once
            for fut in inflight:
                fut.cancel()
            tally.bar.close()
            print("rotorreg: interrupted: finishing the pairs in progress (Ctrl-C again to stop at once)",
                  file=sys.stderr, flush=True)
            try:
                for fut in list(inflight):
                    try:
                        _, out = fut.result()
                    except Exception:  # noqa: BLE001 - cancelled, or lost with a dead worker: --resume redoes it
                        continue
                    for pair_id, status, line in out:
                        tally.record(pair_id, status, line)
            except KeyboardInterrupt:
                _kill_workers(executor)
            raise
        finally:
            if broken:
                _kill_workers(executor)
            executor.shutdown(wait=True, cancel_futures=True)


def run_batch(manifest, results, *, jobs=None, resume=False, options, progress=False) -> BatchSummary:
    """Align every pair of ``manifest``, appending one JSON record per pair to ``results``.

    ``options`` are keyword arguments of :func:`rotorreg.pipeline.align_files` shared by all pairs
    (method, scale, robust, inlier_threshold, invert, drop_invalid, allow_degenerate). Returns a
    :class:`BatchSummary`. Raises :class:`~rotorreg.errors.FileError` for a bad manifest (exit 1)
    and :class:`~rotorreg.errors.UsageError` for a results path that names an input (exit 2), before
    any pair runs. On Ctrl-C the finished records are flushed and ``KeyboardInterrupt`` re-raised.
    """
    t0 = time.perf_counter()
    manifest, results = os.fspath(manifest), os.fspath(results)
    options = dict(options or {})
    jobs = _default_jobs() if jobs is None else max(1, int(jobs))
    method = _start_method() if jobs > 1 else None
    if method == "forkserver":
        _start_server_early(method)
    _check_results_path(results, manifest)
    pairs = read_manifest(manifest)
    _check_results_against_pairs(results, pairs)

    notes = []
    done, dropped = _read_done(results) if resume else ({}, False)
    if dropped:
        notes.append("an incomplete last line of the results (an interrupted write) was dropped")
    order = {p["id"]: i for i, p in enumerate(pairs)}
    todo = [p for p in pairs if p["id"] not in done]
    skipped = [p for p in pairs if p["id"] in done]
    failed_before = [p["id"] for p in skipped if done[p["id"]] == "error"]
    if failed_before:
        notes.append(f"{len(failed_before)} of the failures are error records kept from an earlier run "
                     f"(--resume skips them; run without --resume to retry)")

    jobs = min(jobs, len(todo))
    writer = _ResultsWriter(results, truncate=not resume)
    bar = _Progress(len(todo), progress)
    tally = _Tally(writer, bar)
    try:
        if jobs <= 1:
            _run_in_process(todo, options, tally)
        else:
            _run_pool(todo, options, jobs, tally, method)
        bar.update(tally.ok + tally.failed, tally.failed, force=True)
    except KeyboardInterrupt:
        bar.close()
        try:
            writer.close()
        finally:
            print(f"rotorreg: batch interrupted: {tally.ok + tally.failed} of {len(todo)} pairs recorded in "
                  f"{results}; run the same command with --resume to do the rest", file=sys.stderr, flush=True)
        raise
    finally:
        bar.close()
        writer.close()
    return BatchSummary(ok=tally.ok, failed=tally.failed + len(failed_before),
                        skipped=len(skipped) - len(failed_before), seconds=time.perf_counter() - t0,
                        results=results, failed_before=len(failed_before),
                        failed_ids=sorted(failed_before + tally.failed_ids, key=order.__getitem__), notes=notes)

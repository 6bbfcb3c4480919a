"""The local engine: the pairs run in this process (one job) or in a pool of worker processes.

``jobs == 1`` runs in this process. Otherwise a ``ProcessPoolExecutor`` whose workers each get one
BLAS thread (``OPENBLAS_NUM_THREADS=1`` etc. unless set). Start method: ``fork`` on Linux when this
process is still single-threaded and has not imported numpy (the parent only parses, dispatches and
writes; it never loads numpy); otherwise ``forkserver``, started early and pre-importing
:mod:`rotorreg.pipeline`, so workers are forked from a clean single-threaded server rather than from a
process whose BLAS thread pool is running; ``spawn`` where neither exists.
``ROTORREG_BATCH_START_METHOD`` forces one (tests, benchmarks). Pairs are sent in chunks sized on the
fly from the measured time per pair (about 50 ms of work per chunk, 1 pair until measured), two
chunks in flight per worker. A worker that dies (segfault, OOM kill) loses only the chunks in flight:
their pairs are rerun one at a time in a new pool, and a pair that kills a worker on its own gets an
error record. Workers ignore SIGINT (Ctrl-C is the parent's: it stops dispatching, records the pairs
in progress, re-raises) and exit by themselves within a second when the parent dies (``kill -9``).
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager

from ..errors import RotorregError
from .manifest import one_line
from .task import THREAD_VARS, Chunks, align_chunk, align_pair

__all__ = ["LocalEngine", "default_jobs", "START_METHOD"]

#: multiprocessing start method of the worker pool: "auto" (see :func:`_start_method`), or a fixed one.
START_METHOD = os.environ.get("ROTORREG_BATCH_START_METHOD", "auto")
_CHUNK_SECONDS = 0.05       # aim for this much work per task sent to a worker
_MAX_CHUNK = 32
#: what the dying-worker error record says
WORKER_DIED = "internal error: the worker process died while aligning this pair (crash or out of memory)"


def default_jobs() -> int:
    """The number of cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


class LocalEngine:
    """Runs pairs here (``jobs == 1``) or in a pool of ``jobs`` worker processes.

    Parameters
    ----------
    jobs : int or None
        Worker processes; ``None`` means one per core.
    """

    name = "local"

    def __init__(self, jobs=None):
        self.jobs = default_jobs() if jobs is None else max(1, int(jobs))
        self.notes = []
        self.method = _start_method() if self.jobs > 1 else None
        if self.method == "forkserver":
            _start_server_early(self.method)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def run(self, todo, options, tally):
        """Align every pair of ``todo``, recording each through ``tally``."""
        jobs = min(self.jobs, len(todo))
        if jobs <= 1:
            for pair in todo:
                tally.record(pair["id"], *align_pair(pair, options, tally.drawing))
        else:
            _run_pool(todo, options, jobs, tally, self.method)


# --------------------------------------------------------------------------------------------
# worker processes


def _watch_parent(parent_pid, ppid):
    import time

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


class _Stopped(BaseException):
    """SIGTERM or SIGHUP in a worker: unwinds the pair in progress (its staged outputs are removed)."""


def _stop(signum, frame):
    raise _Stopped(signum)


def _worker_init(parent_pid):
    import signal
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to handle
    for sig in (signal.SIGTERM, signal.SIGHUP):     # a signal to the whole group: clean up, then go
        signal.signal(sig, _stop)
    threading.Thread(target=_watch_parent, args=(parent_pid, os.getppid()), daemon=True).start()


def _worker_chunk(chunk, options, drawing=None):
    """:func:`align_chunk` in a pool worker: on SIGTERM/SIGHUP the pair in progress cleans up its
    temporary files as it unwinds, and the worker exits with 128 + the signal number."""
    try:
        return align_chunk(chunk, options, drawing)
    except _Stopped as stop:
        os._exit(128 + stop.args[0])


@contextmanager
def _single_threaded_blas():
    """Set the BLAS/OpenMP thread variables to 1 (unless the user set them) for the workers started inside."""
    added = [v for v in THREAD_VARS if v not in os.environ]
    for v in added:
        os.environ[v] = "1"
    try:
        yield
    finally:
        for v in added:
            os.environ.pop(v, None)


def _start_method() -> str:
    """``fork`` on Linux while this process is still single-threaded and has not loaded numpy (the
    ``rotorreg batch`` command: no BLAS thread pool here), otherwise ``forkserver`` (a clean
    single-threaded server forks the workers), else ``spawn``."""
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
        raise RotorregError("cannot start worker processes for -j/--jobs > 1 (a worker exited while "
                            "starting; see the messages above); run with -j 1 to align in this process") from exc


def _run_pool(todo, options, jobs, tally, method):
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    chunks = Chunks(todo, _CHUNK_SECONDS, _MAX_CHUNK)
    window = 2 * jobs
    ctx = _mp_context(method)
    while chunks:
        if ctx.get_start_method() == "fork" and _start_method() != "fork":
            ctx = _mp_context()     # a new pool after a dead worker: this process may have loaded numpy since
        with _single_threaded_blas():
            executor = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init,
                                           initargs=(os.getpid(),))
        inflight = {}
        broken = False
        try:
            _check_workers_start(executor)
            while True:
                while not broken and (nxt := chunks.next(len(inflight), window)) is not None:
                    with _single_threaded_blas():     # workers start lazily, on submit
                        fut = executor.submit(_worker_chunk, nxt[0], options, tally.drawing)
                    inflight[fut] = nxt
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
                            tally.record_error(chunk[0], WORKER_DIED)
                        else:
                            chunks.lost(chunk)
                        continue
                    except Exception as exc:  # noqa: BLE001 - e.g. a pickling problem: fail the chunk, go on
                        for pair in chunk:
                            tally.record_error(pair, f"internal error: {type(exc).__name__}: {one_line(exc)}")
                        continue
                    for item in out:
                        tally.record(*item)
                    chunks.measured(seconds, len(out))
                if broken and not inflight:
                    break
        except KeyboardInterrupt:
            # stop: cancel what has not started, record what finishes; a second Ctrl-C stops at once
            for fut in inflight:
                fut.cancel()
            try:
                for fut in list(inflight):
                    try:
                        _, out = fut.result()
                    except Exception:  # noqa: BLE001 - cancelled, or lost with a dead worker: --resume redoes it
                        continue
                    for item in out:
                        tally.record(*item)
            except KeyboardInterrupt:
                _kill_workers(executor)
            raise
        finally:
            if broken:
                _kill_workers(executor)
            executor.shutdown(wait=True, cancel_futures=True)

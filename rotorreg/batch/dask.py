"""The Dask engine: the pairs run on the workers of an existing Dask distributed cluster.

This process connects a ``distributed.Client`` to the scheduler, sends the pairs in chunks (a few
chunks in flight per worker thread, as they complete: never the whole manifest at once), and writes
each returned record itself, once per id, exactly as the local engine does. The workers read and
write the pairs' files themselves, by the absolute paths of the manifest: every worker must see the
same files at the same paths (a shared filesystem) and have rotorreg installed.

Submitting
    Chunks of pairs sized on the fly from the measured time per pair (about 0.1 s of work each, one
    pair until measured), at most three chunks in flight per worker thread (asked again every 2 s, so
    workers that join are used); the next chunk goes out as one comes back.

Faults
    A worker that dies (killed, out of memory) loses only its tasks in flight: the scheduler reruns
    them on other workers, and a record that arrives twice is written once. A task whose workers
    keep dying ends, after the scheduler's ``distributed.scheduler.allowed-failures`` retries, in
    ``KilledWorker``: its pairs are rerun one at a time, alone, and a pair that still kills its
    workers gets an error record. Losing the scheduler ends the run with :class:`RotorregError`;
    the records written so far stay, and resuming does the rest. So does a cluster left without any
    worker for a minute (workers without a nanny are not restarted).

Dask is imported only here, and only when the engine starts.
"""

from __future__ import annotations

import secrets
import time

from ..errors import DependencyError, RotorregError, UsageError
from .manifest import one_line
from .task import Chunks, align_chunk, one_blas_thread

__all__ = ["DaskEngine"]

_WORKERS_SECONDS = 60       # for a first worker to join, and for the check task to come back
_CHUNK_SECONDS = 0.1        # aim for this much work per task (a task costs the scheduler ~1 ms)
_MAX_CHUNK = 64
_PER_THREAD = 3             # tasks in flight per worker thread
_REFRESH_SECONDS = 2.0      # how often the number of worker threads is asked again
_IDLE_SECONDS = 2.0         # with nothing finished for this long, check that the cluster still has workers
WORKER_DIED = ("internal error: the Dask workers died while aligning this pair ({attempts} attempts: crash or "
               "out of memory)")


def _distributed():
    try:
        import distributed
    except ImportError as exc:
        raise DependencyError(f"--scheduler needs the Dask distributed package, which cannot be imported "
                              f"({one_line(exc)}): pip install 'rotorreg[dask]'") from exc
    return distributed


def _run_chunk(chunk, options, drawing=None):
    """The Dask task: :func:`~rotorreg.batch.task.align_chunk` with one BLAS thread per worker process."""
    one_blas_thread()
    return align_chunk(chunk, options, drawing)


def _worker_check():
    """Run on a worker first: it can import rotorreg (and which version)."""
    from rotorreg import __version__

    return __version__


class DaskEngine:
    """Runs pairs on a Dask cluster, through ``scheduler`` (an address) or ``client``.

    Parameters
    ----------
    scheduler : str, optional
        The scheduler's address (``tcp://HOST:8786``); the engine opens and closes its own client.
    client : distributed.Client, optional
        An existing client, used as it is and left open.
    """

    name = "dask"

    def __init__(self, scheduler=None, client=None):
        self.scheduler, self.client = scheduler, client
        self._own = client is None
        self.notes = []

    @property
    def where(self) -> str:
        return f"--scheduler {self.scheduler}" if self._own else f"the Dask scheduler {self.scheduler}"

    def __enter__(self):
        distributed = _distributed()
        if self._own:
            try:
                distributed.comm.resolve_address(self.scheduler)
            except ValueError as exc:     # checked first: a Client on a malformed address dies noisily
                raise UsageError(f"--scheduler {self.scheduler}: not a Dask scheduler address ({one_line(exc)}); "
                                 f"expected tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786") from exc
            except OSError as exc:
                raise RotorregError(f"--scheduler {self.scheduler}: cannot resolve the host ({one_line(exc)})") from exc
            try:
                # the connect timeout is Dask's: distributed.comm.timeouts.connect (30 s)
                self.client = distributed.Client(self.scheduler, set_as_default=False, name="rotorreg-batch")
            except (OSError, TimeoutError) as exc:
                raise RotorregError(f"--scheduler {self.scheduler}: cannot connect to a Dask scheduler "
                                    f"({one_line(exc)}); expected the address of a running 'dask scheduler', "
                                    f"e.g. tcp://HOST:8786") from exc
        else:
            self.scheduler = self.client.scheduler.address
        try:
            self._check_workers()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc):
        if self._own and self.client is not None:
            try:
                self.client.close(timeout=2)
            except Exception:  # noqa: BLE001 - a scheduler already gone: nothing left to close
                pass
            self.client = None
        return False

    def _check_workers(self):
        """Fail clearly, before any pair runs, when no worker joins or the workers cannot import rotorreg."""
        from rotorreg import __version__

        distributed = _distributed()
        try:
            self.client.wait_for_workers(1, timeout=_WORKERS_SECONDS)
        except (TimeoutError, distributed.TimeoutError) as exc:
            raise RotorregError(f"{self.where}: no Dask worker joined within {_WORKERS_SECONDS} s; start workers "
                                f"with 'dask worker {self.scheduler}'") from exc
        except OSError as exc:
            raise RotorregError(f"{self.where}: lost the connection to the Dask scheduler "
                                f"({one_line(exc)})") from exc
        fut = self.client.submit(_worker_check, pure=False, key=f"rotorreg-check-{secrets.token_hex(6)}")
        try:
            version = fut.result(timeout=_WORKERS_SECONDS)
        except Exception as exc:  # noqa: BLE001 - the worker's own error, shown
            raise RotorregError(f"{self.where}: the Dask workers cannot run rotorreg ({type(exc).__name__}: "
                                f"{one_line(exc)}); install rotorreg {__version__} on every worker") from exc
        if version != __version__:
            self.notes.append(f"the Dask workers run rotorreg {version}, this process {__version__}")

    def _threads(self) -> int:
        return max(1, sum(self.client.nthreads().values()))

    def run(self, todo, options, tally):
        """Align every pair of ``todo`` on the cluster, recording each through ``tally``."""
        distributed = _distributed()
        client = self.client
        chunks = Chunks(todo, _CHUNK_SECONDS, _MAX_CHUNK)
        inflight = {}             # future -> (chunk, alone)
        token = secrets.token_hex(6)
        count = 0
        threads, asked = self._threads(), time.monotonic()

        def fill():
            nonlocal count, threads, asked
            if time.monotonic() - asked > _REFRESH_SECONDS:
                threads, asked = self._threads(), time.monotonic()
            window = max(2, _PER_THREAD * threads)
            while (nxt := chunks.next(len(inflight), window)) is not None:
                count += 1
                fut = client.submit(_run_chunk, nxt[0], options, tally.drawing, key=f"rotorreg-batch-{token}-{count}",
                                    pure=False)
                inflight[fut] = nxt

        def collect(fut):
            """Record a finished task's pairs; ``KilledWorker``: rerun them alone, or record the pair alone."""
            chunk, alone = inflight.pop(fut)
            try:
                seconds, out = fut.result()
            except distributed.KilledWorker as exc:
                if alone:
                    tally.record_error(chunk[0], WORKER_DIED.format(attempts=exc.allowed_failures + 1))
                else:
                    chunks.lost(chunk)
                return
            except (distributed.CancelledError, OSError) as exc:
                raise self._lost(exc, tally) from exc
            except Exception as exc:  # noqa: BLE001 - e.g. a pickling problem on a worker: fail the chunk
                for pair in chunk:
                    tally.record_error(pair, f"internal error: {type(exc).__name__}: {one_line(exc)}")
                return
            finally:
                fut.release()
            for item in out:
                tally.record(*item)
            chunks.measured(seconds, len(out))

        idle_since = None         # since when the cluster has had no worker, while tasks wait
        try:
            fill()
            while inflight:
                try:
                    with client.as_current():         # distributed.wait uses the current client
                        done = distributed.wait(list(inflight), timeout=_IDLE_SECONDS,
                                                return_when="FIRST_COMPLETED").done
                except distributed.TimeoutError:
                    idle_since = self._check_workers_left(idle_since, tally)
                    continue
                except (distributed.CancelledError, OSError) as exc:    # cancelled: the scheduler is gone
                    raise self._lost(exc, tally) from exc
                idle_since = None
                for fut in done:
                    collect(fut)
                fill()
        except KeyboardInterrupt:
            # stop sending; record what is in flight (a few chunks); a second Ctrl-C stops at once
            try:
                for fut in list(inflight):
                    seconds, out = fut.result()
                    del inflight[fut]
                    for item in out:
                        tally.record(*item)
            except Exception:  # noqa: BLE001 - lost, cancelled: resuming redoes it
                pass
            raise
        finally:
            if inflight:
                try:
                    client.cancel(list(inflight), force=True)
                except Exception:  # noqa: BLE001 - a scheduler already gone
                    pass

    def _check_workers_left(self, idle_since, tally):
        """While tasks wait: fail once the cluster has had no worker for ``_WORKERS_SECONDS`` (else it would hang)."""
        try:
            workers = len(self.client.nthreads())
        except OSError as exc:
            raise self._lost(exc, tally) from exc
        if workers:
            return None
        now = time.monotonic()
        if idle_since is None:
            return now
        if now - idle_since > _WORKERS_SECONDS:
            raise RotorregError(f"{self.where}: no Dask worker left for {_WORKERS_SECONDS} s (they died or left); "
                                f"{tally.done} of {tally.total} pairs recorded in {tally.writer.path}: start workers "
                                f"('dask worker {self.scheduler}') and run the same command with --resume")
        return idle_since

    def _lost(self, exc, tally):
        groups = getattr(exc, "error_groups", None)       # FuturesCancelledError, from wait()
        reason = groups[0].reason if groups else getattr(exc, "reason", None) or one_line(exc) or type(exc).__name__
        return RotorregError(f"{self.where}: lost the connection to the Dask scheduler ({reason}); {tally.done} of "
                             f"{tally.total} pairs recorded in {tally.writer.path}: run the same command with "
                             f"--resume to do the rest")

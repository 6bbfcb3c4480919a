"""What a worker runs: align one pair, or a chunk of pairs, into complete result lines.

The same functions run in a local worker process, in a Dask worker, or in the parent with one job;
they never raise for a bad pair (its record is an error record) and return bytes ready to append.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections import deque

from .manifest import one_line
from .results import error_record

__all__ = ["align_pair", "align_chunk", "Chunks", "THREAD_VARS", "one_blas_thread"]

#: Environment variables set to 1 (unless already set) for worker processes: one BLAS thread each.
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def align_pair(pair, options, drawing=None):
    """Align one manifest pair (and prepare its drawing for the batch recording).

    Parameters
    ----------
    pair : dict
        A pair of :func:`~rotorreg.batch.manifest.read_manifest`.
    options : dict
        Keyword arguments of :func:`rotorreg.pipeline.align_files` shared by all pairs.
    drawing : dict, optional
        With a batch recording: :attr:`rotorreg.batch.recording.BatchRecorder.drawing`.

    Returns
    -------
    status : str
        ``"ok"`` or ``"error"``.
    line : bytes
        The complete JSON line of the record, newline included. Never raises an ``Exception``.
    payload : object or None
        With ``drawing`` and an ok pair: its prepared drawing
        (:func:`rotorreg.batch.recording.prepare_drawing`); None otherwise, or when it failed unexpectedly
        (the parent then reads the pair's files again).
    """
    from ..errors import RotorregError

    try:
        from ..pipeline import align_files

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
        rec["warnings"] = [one_line(w) for w in report.warnings]
    except RotorregError as exc:
        code = getattr(exc, "exit_code", 1)
        rec = error_record(pair, one_line(exc), code if code in (1, 2, 3) else 1)
    except Exception as exc:  # noqa: BLE001 - one bad pair never stops the others
        rec = error_record(pair, f"internal error: {type(exc).__name__}: {one_line(exc)}", 1)
    line = (json.dumps(rec, allow_nan=False) + "\n").encode("utf-8")
    payload = None
    if drawing is not None and rec["status"] == "ok":
        try:
            from .recording import prepare_drawing

            payload = prepare_drawing(rec, report.loaded, options, drawing)
        except Exception:  # noqa: BLE001 - the parent draws it from the files, and reports what fails there
            payload = None
    return rec["status"], line, payload


def align_chunk(chunk, options, drawing=None):
    """Worker task: ``(seconds, [(id, status, line, payload), ...])`` for a list of pairs (see :func:`align_pair`)."""
    t0 = time.perf_counter()
    out = [(pair["id"],) + align_pair(pair, options, drawing) for pair in chunk]
    return time.perf_counter() - t0, out


_limited = False


def one_blas_thread():
    """Limit this worker process to one BLAS thread (it runs one pair per thread), once.

    Before numpy is imported the thread variables suffice; afterwards threadpoolctl (when installed)
    limits the loaded BLAS, unless the user set the variables. Dask's nanny sets them for its workers.
    """
    global _limited
    if _limited:
        return
    _limited = True
    if "numpy" not in sys.modules:
        for var in THREAD_VARS:
            os.environ.setdefault(var, "1")
    elif not any(var in os.environ for var in THREAD_VARS):
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            return
        threadpool_limits(limits=1, user_api="blas")


class Chunks:
    """What an engine sends next: chunks of pairs sized from the measured time per pair, and the
    suspects (the pairs of a chunk lost with a dying worker) one at a time, alone.

    Parameters
    ----------
    todo : list of dict
        The pairs to send.
    seconds : float
        Aim for this much work per chunk (one pair per chunk until measured).
    most : int
        Pairs per chunk at most.
    """

    def __init__(self, todo, seconds, most):
        self.queue, self.suspects = deque(todo), deque()
        self.seconds, self.most = seconds, most
        self.per_pair = None       # measured seconds per pair (moving average)

    def __bool__(self):
        return bool(self.queue or self.suspects)

    def next(self, inflight, window):
        """``(chunk, alone)`` to send now with ``inflight`` tasks out of ``window``, or ``None``.

        A suspect goes out alone (nothing else in flight), so that its worker's death is its own.
        """
        if self.suspects:
            return None if inflight else ([self.suspects.popleft()], True)
        if not self.queue or inflight >= window:
            return None
        size = 1 if self.per_pair is None else int(self.seconds / max(self.per_pair, 1e-6))
        size = max(1, min(size, self.most, math.ceil(len(self.queue) / window)))
        return [self.queue.popleft() for _ in range(min(size, len(self.queue)))], False

    def lost(self, chunk):
        """The pairs of a chunk whose worker died: each is sent again, alone."""
        self.suspects.extend(chunk)

    def measured(self, seconds, pairs):
        """A chunk of ``pairs`` took ``seconds`` of work."""
        t = seconds / max(1, pairs)
        self.per_pair = t if self.per_pair is None else 0.7 * self.per_pair + 0.3 * t

"""One Rerun recording of a whole batch: a ``pair`` timeline with one step per manifest pair.

The recording is written by this (the parent) process, in manifest order, so it is the same for both
engines and after ``--resume``: each pair's step is its place in the manifest; an ``ok`` pair is drawn
with its record's transform and metrics; an error record is logged as a failure at its step. Records
of pairs that did not run (an interrupted batch) are left out.

While a batch runs, each worker also *prepares* the drawing of its ok pairs (:func:`prepare_drawing`:
the subsampled points, colours, residual histogram and metrics, from the arrays it has loaded anyway)
and sends it with the record; :class:`BatchRecorder` logs the prepared pairs as they come, in order
(the shift of a pair depends on the pairs before it). A pair without a prepared drawing (a record kept
from an earlier run by ``--resume``, or one a worker could not prepare) has its files read again here,
which gives the same drawing: both start from the record's transform (:func:`_fitted`).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

__all__ = ["record_batch", "BatchRecorder", "prepare_drawing", "MAX_HELD"]

#: Prepared drawings held while an earlier pair has no record yet (e.g. one rerun alone after a worker
#: died); beyond this, a pair's drawing is dropped and its files are read again when its turn comes.
MAX_HELD = 512


def _records(results) -> dict:
    """The last record of each id in a results file (complete lines only)."""
    out = {}
    with open(results, "rb") as fh:
        for raw in fh:
            if not raw.endswith(b"\n"):
                break
            try:
                rec = json.loads(raw)
            except ValueError:
                continue
            if isinstance(rec, dict) and "id" in rec:
                out[str(rec["id"])] = rec
    return out


def _parsed(record) -> dict:
    """A record given as its JSON line (bytes) or already parsed."""
    return json.loads(record) if isinstance(record, (bytes, str)) else record


def _fitted(rec, invert):
    """The record's ``T_target_source`` with the fit attributes the batch recording plots."""
    import numpy as np

    from ..transform import Transform

    rot = rec.get("rotation")
    if isinstance(rot, dict) and "matrix" in rot and "quaternion_wxyz" in rot:   # as written: no checks to redo
        T = Transform(rot["matrix"], rec["translation"], rec["scale"], rot["quaternion_wxyz"])
    else:
        T = Transform.from_matrix(np.asarray(rec["matrix"], dtype=np.float64))
    if invert:                      # the record holds T_source_target; the picture maps source onto target
        T = T.inverse()
    T.rmse = rec["metrics"]["rmse"]
    T.degeneracy = rec["diagnostics"]["degeneracy"]
    T.robust = rec.get("robust")
    return T


def prepare_drawing(record, loaded, options, drawing, compact=True):
    """The prepared drawing of an ok pair (:func:`rotorreg.recording.prepare_batch_pair`), or a message.

    Parameters
    ----------
    record : dict
        The pair's ok record.
    loaded : tuple
        ``(source, target, P, Q, info)``: the loaded scans and the paired points (``P``, ``Q`` ``(N, 3)``).
    options : dict
        The batch's align options (``invert`` matters here).
    drawing : dict
        ``{"up", "max_points"}``: the ``--rerun-up`` (or None: by the pair's formats) and points per layer.
    compact : bool
        Points as float32 when the pair needs no shift of its own (see :func:`~rotorreg.recording.prepare_batch_pair`).

    Returns
    -------
    object or str
        The prepared pair, or ``"cannot draw: ..."`` when the pair cannot be drawn.
    """
    import numpy as np

    from ..errors import RotorregError
    from ..files import one_line
    from ..recording import BATCH_MAX_POINTS, default_up, prepare_batch_pair

    src, tgt, P, Q, info = loaded
    try:
        T = _fitted(record, options.get("invert", False))
        inliers = None
        if T.robust is not None:
            inliers = np.linalg.norm(T.apply(P) - Q, axis=1) <= T.robust["threshold"]
        faces = info["identity"]
        return prepare_batch_pair(P, Q, T, inliers=inliers, source_faces=src.faces if faces else None,
                                  target_faces=tgt.faces if faces else None,
                                  max_points=drawing["max_points"] or BATCH_MAX_POINTS,
                                  up=drawing["up"] or default_up(tgt.format, src.format), compact=compact)
    except RotorregError as exc:
        return f"cannot draw: {one_line(exc)}"


def _prepare_from_files(pair, record, options, drawing):
    """:func:`prepare_drawing` of a pair whose files are read again (here), not compact."""
    from .. import io
    from ..errors import RotorregError
    from ..files import one_line
    from ..pipeline import pair_points

    try:
        src, tgt = io.load(pair["source"]), io.load(pair["target"])
        P, Q, _, info = pair_points(src, tgt, correspondences=pair["correspondences"], weights=pair["weights"],
                                    drop_invalid=options.get("drop_invalid", False))
    except RotorregError as exc:        # the files changed since the pair ran
        return f"cannot draw: {one_line(exc)}"
    return prepare_drawing(record, (src, tgt, P, Q, info), options, drawing, compact=False)


class BatchRecorder:
    """Writes the batch recording while the batch runs: each pair's step logged as soon as it and all
    the pairs before it have a record (the Rerun import and the file are opened in a thread, meanwhile).

    Parameters
    ----------
    pairs : list of dict
        The pairs of :func:`~rotorreg.batch.manifest.read_manifest`, in manifest order.
    rrd : str
        The ``.rrd`` file to write (atomically, through :class:`rotorreg.files.OutputGroup`).
    options : dict, optional
        The batch's align options (``invert``, ``drop_invalid`` matter here).
    up : str, optional
        The up axis; default by the first pair's file formats (see :func:`rotorreg.recording.default_up`).
    max_points : int, optional
        Points logged per layer and pair (default :data:`rotorreg.recording.BATCH_MAX_POINTS`).
    earlier : dict, optional
        ``{id: record}`` of the pairs that will not run (kept from an earlier run by ``--resume``).
    first : dict, optional
        The pair whose formats give the default up axis (default: the first pair).

    Nothing is imported here (numpy, rerun): only in the thread of :meth:`start`, called once the
    engine's workers have started (a local pool forks them from this process).
    """

    def __init__(self, pairs, rrd, *, options=None, up=None, max_points=None, earlier=None, first=None):
        self.pairs, self.rrd, self.options = pairs, rrd, options or {}
        #: what the workers need to prepare a drawing (see :func:`prepare_drawing`)
        self.drawing = {"up": up, "max_points": None if max_points is None else int(max_points)}
        self._step = {str(p["id"]): i for i, p in enumerate(pairs)}
        self._ready = {}            # step -> (status, record line (bytes) or record, prepared drawing or None)
        for pair_id, record in (earlier or {}).items():
            if pair_id in self._step:
                self._ready[self._step[pair_id]] = (record.get("status"), record, None)
        self._next = 0
        self._held = 0              # prepared drawings in _ready
        self.logged = 0
        self._rec = self._error = self._thread = None
        self._first = first if first is not None else (pairs[0] if pairs else None)

    def start(self) -> None:
        """Import Rerun and open the file in a thread (once; e.g. when the workers have started)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._open, name="rotorreg-batch-recording", daemon=True)
            self._thread.start()

    def _open(self):
        try:
            from ..recording import BATCH_MAX_POINTS, BatchRecording, default_up

            up, first = self.drawing["up"], self._first
            if up is None:
                up = default_up(*(Path(first[k]).suffix for k in ("target", "source"))) if first else "z"
            self._rec = BatchRecording(self.rrd, up=up, max_points=self.drawing["max_points"] or BATCH_MAX_POINTS)
        except BaseException as exc:  # noqa: BLE001 - raised in the batch's thread by finish()
            self._error = exc

    def add(self, pair_id, status, line, payload=None) -> None:
        """A record written by the batch (``line``, bytes) and its prepared drawing (or None)."""
        step = self._step.get(str(pair_id))
        if step is None:
            return
        if payload is not None and not isinstance(payload, str):
            if self._held >= MAX_HELD:
                payload = None
            else:
                self._held += 1
        self._ready[step] = (status, line, payload)     # the line is parsed only when needed
        self.start()
        if self._rec is not None and self._error is None:
            try:
                self._drain(final=False)
            except Exception as exc:  # noqa: BLE001 - the recording's failure never stops the batch: see finish()
                self._error = exc

    def _drain(self, final):
        rec, n = self._rec, len(self.pairs)
        while self._next < n:
            item = self._ready.pop(self._next, None)
            if item is None and not final:
                return
            step, pair = self._next, self.pairs[self._next]
            self._next += 1
            if item is None:                 # no record: the pair did not run
                continue
            status, record, payload = item
            if payload is not None and not isinstance(payload, str):
                self._held -= 1
            if status == "ok" and (payload is None or (not isinstance(payload, str) and not rec.fits(payload))):
                # no drawing, or a compact one where the batch's shift is not zero: read the files
                payload = _prepare_from_files(pair, _parsed(record), self.options, self.drawing)
            if status != "ok":
                rec.log_failure(step, pair["id"], _parsed(record).get("error", "failed"))
            elif isinstance(payload, str):
                rec.log_failure(step, pair["id"], payload)
            else:
                rec.log_prepared(step, pair["id"], payload)
            self.logged += 1

    def finish(self) -> int:
        """Log the remaining pairs in order, close the recording and return the number of pairs logged."""
        self.start()
        self._thread.join()
        if self._error is not None:
            self.discard()
            raise self._error
        try:
            self._drain(final=True)
        except BaseException:
            self._rec.discard()
            raise
        self._rec.close()
        return self.logged

    def discard(self) -> None:
        """Abandon the recording (the batch failed): the file is not written."""
        if self._thread is not None:
            self._thread.join()
            if self._rec is not None:
                self._rec.discard()


def record_batch(pairs, results, rrd, *, options=None, up=None, max_points=None) -> int:
    """Write the batch recording ``rrd`` of ``pairs`` (the manifest, in order) from ``results``.

    Every ok pair's files are read again (see :class:`BatchRecorder` for the recording made while a batch
    runs, which need not). ``pairs``, ``rrd``, ``options``, ``up`` and ``max_points`` are those of
    :class:`BatchRecorder`; ``results`` is the results file the batch wrote.

    Returns
    -------
    int
        The number of pairs logged (ok and failed).
    """
    records = _records(results)
    first = next((p for p in pairs if str(p["id"]) in records), None)
    return BatchRecorder(pairs, rrd, options=options, up=up if first or up else "z", max_points=max_points,
                         earlier=records, first=first).finish()

"""One Rerun recording of a whole batch: a ``pair`` timeline with one step per manifest pair.

The recording is made by this (the parent) process from the results file after the engine has run, so
it is the same for both engines and after ``--resume``: each pair's step is its place in the manifest;
an ``ok`` record's files are read again (every engine needs them at the same paths anyway) and drawn
with the record's transform and metrics; an error record is logged as a failure at its step. Records
of pairs that did not run (an interrupted batch) are left out.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["record_batch"]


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


def _fitted(rec, invert):
    """The record's ``T_target_source`` with the fit attributes the batch recording plots."""
    import numpy as np

    from ..transform import Transform

    T = Transform.from_matrix(np.asarray(rec["matrix"], dtype=np.float64))
    if invert:                      # the record holds T_source_target; the picture maps source onto target
        T = T.inverse()
    T.rmse = rec["metrics"]["rmse"]
    T.degeneracy = rec["diagnostics"]["degeneracy"]
    T.robust = rec.get("robust")
    return T


def record_batch(pairs, results, rrd, *, options=None, up=None, max_points=None) -> int:
    """Write the batch recording ``rrd`` of ``pairs`` (the manifest, in order) from ``results``.

    Parameters
    ----------
    pairs : list of dict
        The pairs of :func:`~rotorreg.batch.manifest.read_manifest`, in manifest order.
    results : str
        The results file the batch wrote.
    rrd : str
        The ``.rrd`` file to write (atomically, through :class:`rotorreg.files.OutputGroup`).
    options : dict, optional
        The batch's align options (``invert``, ``drop_invalid`` matter here).
    up : str, optional
        The up axis; default by the first pair's file formats (see :func:`rotorreg.recording.default_up`).
    max_points : int, optional
        Points logged per layer and pair (default :data:`rotorreg.recording.BATCH_MAX_POINTS`).

    Returns
    -------
    int
        The number of pairs logged (ok and failed).
    """
    import numpy as np

    from .. import io
    from ..errors import RotorregError
    from ..files import one_line
    from ..pipeline import pair_points
    from ..recording import BATCH_MAX_POINTS, BatchRecording, default_up

    options = options or {}
    records = _records(results)
    logged = 0
    rec_up = up
    if rec_up is None:
        first = next((p for p in pairs if str(p["id"]) in records), None)
        rec_up = default_up(*(Path(first[k]).suffix for k in ("target", "source"))) if first else "z"
    with BatchRecording(rrd, up=rec_up, max_points=max_points or BATCH_MAX_POINTS) as rec:
        for step, pair in enumerate(pairs):
            record = records.get(str(pair["id"]))
            if record is None:
                continue
            logged += 1
            if record.get("status") != "ok":
                rec.log_failure(step, pair["id"], record.get("error", "failed"))
                continue
            try:
                src, tgt = io.load(pair["source"]), io.load(pair["target"])
                P, Q, _, info = pair_points(src, tgt, correspondences=pair["correspondences"],
                                            weights=pair["weights"], drop_invalid=options.get("drop_invalid", False))
                T = _fitted(record, options.get("invert", False))
                inliers = None
                if T.robust is not None:
                    inliers = np.linalg.norm(T.apply(P) - Q, axis=1) <= T.robust["threshold"]
                faces = info["identity"]
                rec.log_pair(step, pair["id"], P, Q, T, inliers=inliers,
                             source_faces=src.faces if faces else None, target_faces=tgt.faces if faces else None,
                             up=up or default_up(tgt.format, src.format))
            except RotorregError as exc:        # the files changed since the pair ran
                rec.log_failure(step, pair["id"], f"cannot draw: {one_line(exc)}")
    return logged
